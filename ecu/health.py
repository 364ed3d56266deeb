"""Per-minute health of an ECU run, so that a drift over an hour shows as a trend: deadline
misses, fallback and FAULT cycles, command-period p99 deviation, tick-to-command latency p99,
solve time p99, resident memory, CPU time, the bus socket's queue depths, and the CPU time the
hypervisor stole from the machine (dbc.realtime.host_steal_s: a miss in a minute with steal is
not the ECU's own).

The runtime calls `record` once per cycle (a hook at the end of EcuRuntime.cycle) and puts
`series()` in its summary. Memory is bounded: one minute of per-cycle values (about 1,700
cycles) plus one row per minute, MAX_WINDOWS of them.
"""

import math
import time

import numpy as np

from dbc.limits import ECU_CYCLE_S
from dbc.realtime import host_steal_s, rss_bytes, socket_queue_bytes

WINDOW_S = 60.0              # one row per minute of the ECU's clock (simulation time in lockstep)
MAX_WINDOWS = 24 * 60        # a day of rows; later minutes are counted in `dropped_windows`
QUEUE_EVERY_CYCLES = 10      # bus queue depths sampled every this many cycles (an ioctl each)
COUNTER_KEYS = ("deadline_misses", "fallback_cycles", "fault_cycles", "overruns", "solver_failures")


def _p(values, q):
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return round(float(np.percentile(v, q)) * 1e3, 4) if v.size else None


def _since(start_s, now_s):
    return None if start_s is None or now_s is None else round((now_s - start_s) * 1e3, 1)


class HealthSeries:
    def __init__(self, bus, time_dilation: float = 1.0, window_s: float = WINDOW_S):
        self.bus = bus
        self.dilation = time_dilation
        self.window_s = window_s * time_dilation
        self.rows = []
        self.dropped_windows = 0
        self._start = None
        self._last_sent = math.nan
        self._n = 0
        self._last = dict.fromkeys(COUNTER_KEYS, 0)      # the counters after the previous cycle
        self._new_window()

    def _new_window(self):
        self._periods, self._latency, self._solve = [], [], []
        self._rx_max = self._tx_max = None
        self._cpu0 = time.process_time()
        self._steal0 = host_steal_s()
        self._base = dict(self._last)

    def record(self, tick_s: float, sent_s: float, latency_s: float, solve_s: float, counters) -> None:
        """One cycle: its tick, when its command went out (NaN: none), latency and solve time."""
        if self._start is None:
            self._start = tick_s
        elif tick_s - self._start >= self.window_s:
            self._close(partial=False)
            self._start += self.window_s * math.floor((tick_s - self._start) / self.window_s)
        self._last = {k: getattr(counters, k) for k in COUNTER_KEYS}
        if math.isfinite(sent_s):
            if math.isfinite(self._last_sent):
                self._periods.append(abs((sent_s - self._last_sent) / self.dilation - ECU_CYCLE_S))
            self._last_sent = sent_s
        self._latency.append(latency_s)
        self._solve.append(solve_s)
        self._n += 1
        if self._n % QUEUE_EVERY_CYCLES == 0:
            q = socket_queue_bytes(self.bus)
            if q:
                self._rx_max = max(self._rx_max or 0, q["rx"])
                self._tx_max = max(self._tx_max or 0, q["tx"])

    def _close(self, partial: bool) -> None:
        if len(self.rows) >= MAX_WINDOWS:
            self.dropped_windows += 1
        else:
            row = {"minute": len(self.rows) + self.dropped_windows, "t_start_s": round(self._start / self.dilation, 3),
                   "partial": partial, "cycles": len(self._solve)}
            row.update({k: self._last[k] - self._base[k] for k in COUNTER_KEYS})
            row.update(period_ms_p99_dev=_p(self._periods, 99), latency_ms_p99=_p(self._latency, 99),
                       solve_ms_p99=_p(self._solve, 99), rss_mb=round(rss_bytes() / 2 ** 20, 2),
                       cpu_s=round(time.process_time() - self._cpu0, 3),
                       rx_queue_bytes_max=self._rx_max, tx_queue_bytes_max=self._tx_max,
                       host_steal_ms=_since(self._steal0, host_steal_s()))
            self.rows.append(row)
        self._new_window()

    def series(self) -> list:
        """The rows so far, the minute in progress closed as a partial row."""
        if self._start is not None and self._solve:
            self._close(partial=True)
        return self.rows
