"""What the ECU counts and publishes: the counters, the per-cycle records, the telemetry frames
of a cycle and the stop summary (docs/timing.md §4)."""

from dataclasses import dataclass, field

import numpy as np

from dbc.limits import ECU_CYCLE_S
from dbc.reference import lane_change_reference

HISTORY = 1 << 17                # per-cycle records kept (ring): 76 min at 35 ms, fixed memory


@dataclass
class Counters:
    cycles: int = 0
    deadline_misses: int = 0
    overruns: int = 0
    skipped_slots: int = 0
    solver_failures: int = 0
    fallback_cycles: int = 0
    fault_cycles: int = 0
    stale_input_cycles: int = 0
    init_cycles: int = 0
    held_cycles: dict = field(default_factory=lambda: {"stale": 0, "conflict": 0})   # FALLBACK without a solve
    consecutive_misses: int = 0
    consecutive_misses_max: int = 0
    max_lateness_s: float = 0.0
    mode_changes: list = field(default_factory=list)


class History:
    """Fixed-size per-cycle records (no growth over a long run)."""
    FIELDS = ("tick_s", "lateness_s", "latency_s", "input_age_s", "mode", "sent_s",
              "to_worker_s", "worker_s", "to_send_s")

    def __init__(self, size: int = HISTORY):
        self.size = size
        self.n = 0
        self.data = {name: np.full(size, np.nan) for name in self.FIELDS}

    def add(self, **values):
        i = self.n % self.size
        for name, value in values.items():
            self.data[name][i] = value
        self.n += 1

    def valid(self, name: str) -> np.ndarray:
        """The finite values, oldest first (once the ring has wrapped, too: periods are diffs of these)."""
        column = self.data[name][: min(self.n, self.size)]
        if self.n > self.size:
            column = np.roll(column, -(self.n % self.size))
        return column[np.isfinite(column)]


def _pct(values, q):
    return round(float(np.percentile(values, q)) * 1e3, 4) if len(values) else None


def telemetry_frames(packer, k: int, mode: int, solver_status: int, result, c: Counters, rejected_frames: int,
                     latency_s: float, input_age_s: float, lateness_s: float, scenario, state, counter_start: int = 0) -> list:
    """ECU_STATUS, ECU_COUNTERS, ECU_TIMING and (with inputs) ECU_REF of cycle k (its number on the
    bus); the cycle and the cumulative counters roll over (DBC CounterMode, the Packer takes them
    mod 2^length), plus `counter_start` (a test hook for the wrap test); the rest saturates."""
    frames = [
        packer.pack("ECU_STATUS", {
            "ecu_mode": mode, "solver_status": solver_status,
            "sqp_iterations": result.iterations if result is not None else 0,
            "qp_iterations": result.qp_iterations if result is not None else 0,
            "solve_time": result.solve_time_s if result is not None else 0.0,
            "ecu_cycle": k, "consecutive_misses": c.consecutive_misses}, saturate=True),
        packer.pack("ECU_COUNTERS", {name: value + counter_start for name, value in (
            ("deadline_miss_count", c.deadline_misses), ("overrun_count", c.overruns + c.skipped_slots),
            ("fallback_cycle_count", c.fallback_cycles), ("stale_input_count", c.stale_input_cycles),
            ("rejected_frame_count", rejected_frames))}, saturate=True),
        packer.pack("ECU_TIMING", {
            "solver_failure_count": c.solver_failures + counter_start, "max_lateness": c.max_lateness_s,
            "cycle_latency": latency_s, "input_age": input_age_s if np.isfinite(input_age_s) else 0.1023,
            "wakeup_lateness": max(lateness_s, 0.0)}, saturate=True),
    ]
    if scenario is not None and state is not None:
        y, psi, r = lane_change_reference(state.x_m, state.vx_mps, scenario.ref_amplitude_m,
                                          scenario.ref_slope_per_m, scenario.ref_inflection_x_m)
        frames.append(packer.pack("ECU_REF", {"y_ref": float(y), "psi_ref": float(psi), "r_ref": float(r)}, saturate=True))
    return frames


def summary(ecu, wall_s: float, cpu_s: float) -> dict:
    """The JSON summary `ecu run` prints when it stops (ecu.runtime.EcuRuntime)."""
    c, h, worker = ecu.counters, ecu.history, ecu.worker
    sent = h.valid("sent_s")
    periods = np.diff(sent) / ecu.time_dilation if len(sent) > 1 else np.array([])
    n_solves = min(worker.solves, len(worker.solve_times_s))
    solve = worker.solve_times_s[:n_solves]          # late ones too
    feedback = worker.feedback_times_s[:n_solves]
    parts = ("to_worker", "worker", "to_send")
    return {
        "controller": ecu.controller.name, "mode": "lockstep" if ecu.lockstep else "realtime",
        "cycles": c.cycles, "deadline_misses": c.deadline_misses, "overruns": c.overruns,
        "skipped_slots": c.skipped_slots, "max_lateness_ms": round(c.max_lateness_s * 1e3, 4),
        "consecutive_misses_max": c.consecutive_misses_max, "solver_failures": c.solver_failures,
        "fallback_cycles": c.fallback_cycles, "fault_cycles": c.fault_cycles, "init_cycles": c.init_cycles,
        "held_cycles": dict(c.held_cycles),
        "stale_input_cycles": c.stale_input_cycles, "rejected_frames": ecu.inputs.rejected_frames,
        "rx": ecu.inputs.receiver.stats(), "snapshots": ecu.inputs.snapshots,
        "samples": ecu.inputs.assembly_stats(), "remeet_cycles": ecu.remeets,
        "stop_reason": ecu.stop_reason, "fault_cause": ecu.fault_cause, "scenario_ended": ecu.scenario_ended,
        "bus": ecu.bus.status() if hasattr(ecu.bus, "status") else None,
        "injected_delays": worker.injection.delays_done, "injected_failures": worker.injection.failures_done,
        "period_ms_mean": round(float(np.mean(periods)) * 1e3, 4) if len(periods) else None,
        "period_ms_p99_dev": _pct(np.abs(periods - ECU_CYCLE_S), 99) if len(periods) else None,
        "period_ms_max": round(float(np.max(periods)) * 1e3, 4) if len(periods) else None,
        "lateness_ms_p50": _pct(h.valid("lateness_s"), 50), "lateness_ms_p99": _pct(h.valid("lateness_s"), 99),
        "latency_ms_p50": _pct(h.valid("latency_s"), 50), "latency_ms_p99": _pct(h.valid("latency_s"), 99),
        "input_age_ms_p99": _pct(h.valid("input_age_s"), 99),
        "latency_parts_ms_p50": {part: _pct(h.valid(part + "_s"), 50) for part in parts},
        "latency_parts_ms_p99": {part: _pct(h.valid(part + "_s"), 99) for part in parts},
        "solves": worker.solves, "solve_ms_p50": _pct(solve, 50), "solve_ms_p99": _pct(solve, 99),
        "solve_ms_max": round(float(np.max(solve)) * 1e3, 4) if len(solve) else None,
        "feedback_ms_p50": _pct(feedback, 50), "feedback_ms_p99": _pct(feedback, 99),
        "speculation_hits": ecu.controller.speculation_hits,
        "mode_changes": c.mode_changes[:200], "final_mode": ecu.mode.name,
        "rss_mb": [round(r / 2 ** 20, 2) for r in ecu.rss], "send_errors": ecu.writer.errors,
        "input_errors": ecu.errors, "rt": ecu.rt_notes, "warm_up_solve_ms": getattr(ecu, "warm_up_solve_ms", None),
        "wall_time_s": round(wall_s, 3), "cpu_time_s": round(cpu_s, 3),
        "health": ecu.health.series(), "health_dropped_windows": ecu.health.dropped_windows,
    }
