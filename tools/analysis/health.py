"""Per-minute health of a run from its trace: what the ECU's frames say minute by minute
(deadline misses, fallback cycles from the rolling counters, command-period p99 deviation, state-
to-command latency p99, solve time p99, bus frames). Minutes are of simulation time, so a
lockstep run bins as a real-time one. The ECU's own series (RSS, CPU time, socket queues, the
host's steal time: not on the bus) come from its summary (`ecu run --summary`) and are merged by minute when given."""

import numpy as np

from dbc.limits import ECU_CYCLE_S
from dbc.messages import BusSolverStatus
from tools.analysis.decoding import bus_to_sim
from tools.analysis.timing import _increments

WINDOW_S = 60.0
PLANT_STALL_S = 0.015        # a gap between state samples (10 ms apart) this long: the plant did not send on time
MERGED_KEYS = ("rss_mb", "cpu_s", "rx_queue_bytes_max", "tx_queue_bytes_max", "host_steal_ms")


def _p99(v):
    v = np.asarray(v, dtype=float)
    return float(np.percentile(v, 99)) if v.size else None


def minute_series(decoded, st, rollover: dict, ecu_health: list | None = None) -> list:
    if st is None or st["t"].size < 2:
        return []
    sim = lambda tb: bus_to_sim(st, np.asarray(tb, dtype=float))   # noqa: E731
    # accepted frames only, as tools/analysis/timing.py: the second copy of each command is refused as a duplicate
    steer = np.asarray(decoded.accepted_times.get("ECU_STEER_CMD", []), dtype=float)
    steer_sim = sim(steer) if steer.size else steer
    t_end = float(st["t"][-1])
    st_bus = np.sort(st["t_bus"])
    cmd_bus = np.asarray([t for t, _ in decoded.commands], dtype=float)
    idx = np.searchsorted(st_bus, cmd_bus, side="right") - 1
    ok = idx >= 0
    lat_ms, lat_t = (cmd_bus[ok] - st_bus[idx[ok]]) * 1e3, sim(cmd_bus[ok]) if ok.any() else np.array([])
    status_t = sim([t for t, _ in decoded.status]) if decoded.status else np.array([])
    solve_ms = np.asarray([v["solve_time"] for _, v in decoded.status], dtype=float) * 1e3
    cnt_t = sim([t for t, _ in decoded.counters]) if decoded.counters else np.array([])
    by_minute = {int(r["minute"]): r for r in (ecu_health or [])}
    rows = []
    for m in range(int(np.ceil(t_end / WINDOW_S)) or 1):
        lo, hi = m * WINDOW_S, (m + 1) * WINDOW_S
        in_steer = steer[(steer_sim >= lo) & (steer_sim < hi)]
        periods = np.diff(in_steer) * 1e3
        sel = (cnt_t >= lo) & (cnt_t < hi)
        # counter increments inside the minute, from the last frame of the minute before
        first = int(np.argmax(sel)) if sel.any() else None
        window = [decoded.counters[i][1] for i in range(max(first - 1, 0), first + int(sel.sum()))] if first is not None else []
        row = {"minute": m, "t_start_s": lo, "partial": hi > t_end, "cycles": int(np.sum((status_t >= lo) & (status_t < hi))),
               "deadline_misses": _increments([v["deadline_miss_count"] for v in window],
                                              rollover.get(("ECU_COUNTERS", "deadline_miss_count"))),
               "fallback_cycles": _increments([v["fallback_cycle_count"] for v in window],
                                              rollover.get(("ECU_COUNTERS", "fallback_cycle_count"))),
               "period_ms_p99_dev": _p99(np.abs(periods - ECU_CYCLE_S * 1e3)),
               "latency_ms_p99": _p99(lat_ms[(lat_t >= lo) & (lat_t < hi)]),
               "solve_ms_p99": _p99(solve_ms[(status_t >= lo) & (status_t < hi)])}
        ecu = by_minute.get(m)
        for key in MERGED_KEYS:
            row[key] = ecu.get(key) if ecu else None
        rows.append(row)
    return rows


def worst(rows: list, key: str):
    """The largest value over the minutes, the last (partial) one included: a miss in it counts."""
    values = [r[key] for r in rows if r.get(key) is not None]
    return max(values) if values else None


def misses_with_plant_stalls(decoded, st) -> dict:
    """Which deadline misses (ECU_STATUS solver_status TIMEOUT) came while the plant, a process of
    its own, was late with its state samples as well. Two processes stalled in the same cycle
    point at the machine (a VM preempted by its host, docs/timing.md §4), not at the ECU's solve.
    A miss's status frame leaves after the send deadline, so its cycle is the ECU period before it;
    a plant gap that overlaps that window counts."""
    miss_t = np.asarray([t for t, v in decoded.status if int(v["solver_status"]) == BusSolverStatus.TIMEOUT], dtype=float)
    out = {"deadline_misses": int(miss_t.size), "with_plant_stall": None, "plant_stalls": None}
    if st is None or st["t_bus"].size < 2:
        return out
    t = np.sort(st["t_bus"])
    gap = np.diff(t)
    stall = gap > PLANT_STALL_S
    g0, g1 = t[:-1][stall], t[1:][stall]
    out["plant_stalls"] = int(stall.sum())
    out["with_plant_stall"] = int(sum(bool(np.any((g0 < m) & (g1 > m - ECU_CYCLE_S))) for m in miss_t))
    return out
