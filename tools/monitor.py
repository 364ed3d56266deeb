"""`hil monitor --bus SPEC`: a live terminal view of a running ECU and plant, in the spirit of
cansniffer and `cantools monitor`, but in the domain's terms.

Every frame passes the same receive checks as in the ECU and the plant (dbc.codec.Receiver),
so what the view shows is what a receiver on that bus would accept; rejected frames are counted
by kind. Shown, refreshed a few times a second: the ECU's mode and solver status, its cycle,
solve time and iterations, the counters of ECU_COUNTERS / ECU_TIMING, the lateral tracking
error (VEH_POSE y against the ECU's ECU_REF y_ref), the vehicle's speed and position, and per
message the rate over the last second and the bus load.

python-can's Notifier delivers the frames (its own receive thread); rich renders. Only the
aggregation in between is ours.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque

import can
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from dbc import messages
from dbc.bus import BITRATE, BusSpecError, open_bus
from dbc.codec import Receiver, load_contract
from tools.dbc_report import frame_bits_worst_case

REFRESH_PER_S = 4.0
RATE_WINDOW_S = 1.0          # per-message rates and bus load over the last second
MODE_STYLE = {"INIT": "yellow", "ACTIVE": "green", "FALLBACK": "bold yellow", "FAULT": "bold red"}


class BusView:
    """What the monitor knows about the bus: latest accepted values and recent frame times."""

    def __init__(self, contract=None, clock=time.monotonic):
        self.contract = contract or load_contract()
        self.receiver = Receiver(self.contract)
        self.clock = clock
        self.latest: dict[str, dict] = {}
        self.frames = 0
        self.modes_seen: list[str] = []      # ECU modes in the order they first appeared
        self._times: dict[str, deque] = {name: deque() for name in self.contract.specs}
        self._lock = threading.Lock()

    def on_message(self, frame: can.Message) -> None:
        """can.Listener-style callback (Notifier thread)."""
        now = self.clock()
        with self._lock:
            self.frames += 1
            spec = self.contract.by_id.get(frame.arbitration_id)
            if spec is not None and not frame.is_extended_id:
                times = self._times[spec.name]
                times.append(now)
                while times and now - times[0] > RATE_WINDOW_S:
                    times.popleft()
            accepted = self.receiver.feed(frame, now=now)
            if accepted is not None:
                name, values, _ = accepted
                self.latest[name] = values
                if name == "ECU_STATUS":
                    mode = messages.ECU_MODES[int(values["ecu_mode"])]
                    if mode not in self.modes_seen:
                        self.modes_seen.append(mode)

    def snapshot(self) -> dict:
        """A consistent copy for rendering (and for tests)."""
        now = self.clock()
        with self._lock:
            rates, bits = {}, 0.0
            for name, times in self._times.items():
                while times and now - times[0] > RATE_WINDOW_S:
                    times.popleft()
                rates[name] = len(times) / RATE_WINDOW_S
                bits += rates[name] * frame_bits_worst_case(self.contract.spec(name).length)
            return {"latest": {k: dict(v) for k, v in self.latest.items()}, "rates_hz": rates,
                    "bus_load_pct": 100.0 * bits / BITRATE, "frames": self.frames, "modes_seen": list(self.modes_seen),
                    "rejected": dict(self.receiver.rejected), "rejected_total": self.receiver.rejected_total}


def _fmt(value, spec: str, unit: str = "") -> str:
    return "-" if value is None else f"{value:{spec}}{unit}"


def _scaled(values: dict, key: str, factor: float):
    return values[key] * factor if key in values else None


def render(snap: dict) -> Group:
    """The view of one snapshot as rich renderables."""
    latest = snap["latest"]
    status, counters, timing = latest.get("ECU_STATUS", {}), latest.get("ECU_COUNTERS", {}), latest.get("ECU_TIMING", {})
    pose, dyn, ref = latest.get("VEH_POSE", {}), latest.get("VEH_DYN", {}), latest.get("ECU_REF", {})
    mode = messages.ECU_MODES[int(status["ecu_mode"])] if "ecu_mode" in status else "no ECU_STATUS yet"
    solver = messages.SOLVER_STATUS[int(status["solver_status"])] if "solver_status" in status else "-"

    ecu = Table(title="ECU", show_header=False, expand=False, min_width=38)
    ecu.add_column("what")
    ecu.add_column("value", justify="right")
    ecu.add_row("mode", Text(mode, style=MODE_STYLE.get(mode, "")))
    ecu.add_row("modes seen", " > ".join(snap["modes_seen"]) or "-")
    ecu.add_row("solver status", solver)
    ecu.add_row("cycle", _fmt(status.get("ecu_cycle"), ".0f"))
    ecu.add_row("solve time", _fmt(_scaled(status, "solve_time", 1e3), ".2f", " ms"))
    ecu.add_row("SQP / QP iterations", f"{_fmt(status.get('sqp_iterations'), '.0f')} / {_fmt(status.get('qp_iterations'), '.0f')}")
    ecu.add_row("tick-to-command latency", _fmt(_scaled(timing, "cycle_latency", 1e3), ".2f", " ms"))
    ecu.add_row("input age", _fmt(_scaled(timing, "input_age", 1e3), ".1f", " ms"))
    ecu.add_row("deadline misses", _fmt(counters.get("deadline_miss_count"), ".0f"))
    ecu.add_row("consecutive misses", _fmt(status.get("consecutive_misses"), ".0f"))
    ecu.add_row("fallback cycles", _fmt(counters.get("fallback_cycle_count"), ".0f"))
    ecu.add_row("stale-input cycles", _fmt(counters.get("stale_input_count"), ".0f"))
    ecu.add_row("overruns", _fmt(counters.get("overrun_count"), ".0f"))
    ecu.add_row("solver failures", _fmt(timing.get("solver_failure_count"), ".0f"))
    ecu.add_row("frames the ECU rejected", _fmt(counters.get("rejected_frame_count"), ".0f"))

    car = Table(title="vehicle and tracking", show_header=False, expand=False, min_width=34)
    car.add_column("what")
    car.add_column("value", justify="right")
    car.add_row("speed vx", _fmt(_scaled(dyn, "vx", 3.6), ".1f", " km/h"))
    car.add_row("position x", _fmt(pose.get("x"), ".1f", " m"))
    car.add_row("lateral y", _fmt(pose.get("y"), ".3f", " m"))
    car.add_row("reference y_ref", _fmt(ref.get("y_ref"), ".3f", " m"))
    error = pose["y"] - ref["y_ref"] if "y" in pose and "y_ref" in ref else None
    car.add_row("tracking error y - y_ref", _fmt(error, "+.3f", " m"))

    bus = Table(title=f"bus: {snap['bus_load_pct']:.1f} % load, {snap['frames']} frames, "
                      f"{snap['rejected_total']} rejected", expand=False)
    bus.add_column("message")
    bus.add_column("rate", justify="right")
    for name, rate in snap["rates_hz"].items():
        if rate > 0:
            bus.add_row(name, f"{rate:.0f} Hz")
    kinds = ", ".join(f"{k} {v}" for k, v in snap["rejected"].items() if v) or "none"
    return Group(_row(ecu, car, bus), Text(f"rejected by kind: {kinds}"))


def _row(*tables) -> Table:
    grid = Table.grid(padding=(0, 2))
    grid.add_row(*tables)
    return grid


def monitor(bus_spec: str, duration_s: float | None = None, console: Console | None = None,
            refresh_per_s: float = REFRESH_PER_S) -> dict:
    """Show the live view until Ctrl-C (or for duration_s); returns the last snapshot.
    Raises BusSpecError when the bus cannot be opened."""
    console = console or Console()
    view = BusView()
    bus = open_bus(bus_spec)
    notifier = can.Notifier(bus, [view.on_message], timeout=0.1)
    end = None if duration_s is None else time.monotonic() + duration_s
    try:
        with Live(render(view.snapshot()), console=console, refresh_per_second=refresh_per_s,
                  transient=False) as live:
            while end is None or time.monotonic() < end:
                time.sleep(1.0 / refresh_per_s)
                live.update(render(view.snapshot()))
    except KeyboardInterrupt:
        pass
    finally:
        notifier.stop()
        bus.shutdown()
    return view.snapshot()


def main(args) -> int:
    try:
        monitor(args.bus, args.duration)
    except BusSpecError as exc:
        print(f"hil monitor: {exc}", file=sys.stderr)
        return 2
    return 0
