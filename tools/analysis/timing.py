"""Bus and ECU timing of a decoded trace: per-message periods, jitter and load; the command
rhythm, state-to-command latency, what the ECU reports about itself (solve time, lateness,
counters, modes). Bus time is the frame timestamps (docs: KPI conventions). Periods, jitter and
the command rhythm use only the frames that passed the receive checks (a flood of bad frames or a
second sender does not make the ECU's rhythm look bad, nor a duplicate copy good); the bus load
counts every frame on the wire."""

from collections import Counter

import numpy as np

from dbc import limits
from dbc.bus import BITRATE
from dbc.messages import ECU_MODES, SOLVER_STATUS
from tools.dbc_report import frame_bits_worst_case


def pct(v, q):
    v = np.asarray(v, dtype=float)
    return float(np.percentile(v, q)) if v.size else None


def stat(v, scale=1.0) -> dict:
    v = np.asarray(v, dtype=float) * scale
    if v.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p99": None, "max": None}
    return {"n": int(v.size), "mean": float(v.mean()), "p50": pct(v, 50), "p99": pct(v, 99), "max": float(v.max())}


def unwrap_counter(values, modulo):
    v = np.asarray(values, dtype=np.int64)
    if v.size == 0:
        return v
    d = np.diff(v) % modulo
    return np.concatenate([[v[0]], v[0] + np.cumsum(d)])


def message_timing(decoded, contract) -> dict:
    duration = decoded.duration_s
    result = {}
    for spec in sorted(contract.specs.values(), key=lambda s: s.frame_id):
        wire = len(decoded.frame_times.get(spec.name, []))
        ts = np.asarray(decoded.accepted_times.get(spec.name, []), dtype=float)
        expected = spec.cycle_time_s * 1000.0 if spec.cycle_time_s else None
        entry = {"id": f"0x{spec.frame_id:03X}", "count": int(ts.size), "wire_count": wire, "expected_ms": expected,
                 "period_ms_mean": None, "jitter_ms_std": None, "jitter_ms_p99": None, "max_gap_ms": None,
                 "bus_load_pct": (100.0 * wire * frame_bits_worst_case(spec.length) / duration / BITRATE)
                 if duration > 0 else None}
        if ts.size >= 2:
            d = np.diff(ts) * 1000.0
            nominal = expected if expected else float(d.mean())
            entry.update(period_ms_mean=float(d.mean()), jitter_ms_std=float(d.std()),
                         jitter_ms_p99=pct(np.abs(d - nominal), 99), max_gap_ms=float(d.max()))
        result[spec.name] = entry
    return result


def _increments(values, modulo: int | None = None) -> int:
    """Events counted by a cumulative counter between its first and last frame: increments modulo
    2^length for a Rollover counter (DBC CounterMode), so a wrap is +1, never a negative or a huge
    jump; rises only for any other (a saturated counter stops rising)."""
    v = np.asarray(values, dtype=np.int64 if modulo else float)
    if v.size < 2:
        return 0
    d = np.diff(v)
    return int(np.sum(d % modulo)) if modulo else int(np.sum(np.clip(d, 0, None)))


TAIL_MARGIN_S = limits.ECU_CYCLE_S    # an ECU cycle after the plant's last state sample still belongs to the run


def ecu_timing(decoded, warmup_s: float, contract=None) -> dict:
    """The ECU's timing over the run: from the first command (plus warmup_s) to one cycle after the
    plant's last state sample. What the ECU sent after that (a tail of FAULT cycles once the plant
    has stopped, from an ECU that was not told of the end) is counted apart, never in the statistics:
    its latency and input age only measure how long ago the plant stopped."""
    steer_t = np.asarray(decoded.accepted_times.get("ECU_STEER_CMD", []), dtype=float)
    t_start = steer_t[0] + warmup_s if steer_t.size else 0.0
    st = np.asarray([t for t, _ in decoded.states], dtype=float)
    t_end = float(st.max()) + TAIL_MARGIN_S if st.size else float("inf")
    nominal_ms = limits.ECU_CYCLE_S * 1000.0
    kept = steer_t[(steer_t >= t_start) & (steer_t <= t_end)] if steer_t.size else steer_t
    periods = np.diff(kept) * 1000.0
    tail = [(t, v) for t, v in decoded.status if t > t_end]
    out = {"warmup_s": warmup_s, "command_frames": int(steer_t.size), "periods_ms": periods,
           "tail_cycles": len(tail),
           "tail_fault_cycles": sum(1 for _, v in tail if int(v["ecu_mode"]) == ECU_MODES.index("FAULT")),
           "period_ms_mean": float(periods.mean()) if periods.size else None,
           "period_ms_std": float(periods.std()) if periods.size else None,
           "period_ms_p99_dev": pct(np.abs(periods - nominal_ms), 99),
           "period_ms_max_gap": float(periods.max()) if periods.size else None}
    # state -> command latency
    ct = np.asarray([t for t, _ in decoded.commands if t_start <= t <= t_end], dtype=float)
    lat = np.array([])
    if st.size and ct.size:
        idx = np.searchsorted(st, ct, side="right") - 1
        ok = idx >= 0
        lat = (ct[ok] - st[idx[ok]]) * 1000.0
    out["latency_ms"] = stat(lat)
    # ECU-reported
    status = [(t, v) for t, v in decoded.status if t <= t_end]          # the run, without the tail
    status_kept = [(t, v) for t, v in status if t >= t_start]
    solve = np.asarray([v["solve_time"] for _, v in status_kept], dtype=float)
    out["solve_ms"] = stat(solve, 1000.0)
    out["qp_iterations"] = stat([v["qp_iterations"] for _, v in status_kept])
    out["sqp_iterations"] = stat([v["sqp_iterations"] for _, v in status_kept])
    timing_run = [(t, v) for t, v in decoded.timing if t <= t_end]
    timing_kept = [v for t, v in timing_run if t >= t_start]
    out["cycle_latency_ms"] = stat([v["cycle_latency"] for v in timing_kept], 1000.0)
    out["input_age_ms"] = stat([v["input_age"] for v in timing_kept], 1000.0)
    out["wakeup_lateness_ms"] = stat([v["wakeup_lateness"] for v in timing_kept], 1000.0)
    out["max_lateness_ms"] = (decoded.timing[-1][1]["max_lateness"] * 1000.0) if decoded.timing else None
    # counters and modes over the whole run (the tail apart)
    from dbc.codec import load_contract
    rollover = (contract or load_contract()).rollover
    counters = [v for t, v in decoded.counters if t <= t_end]
    for key, signal in (("deadline_misses", "deadline_miss_count"), ("overruns", "overrun_count"),
                        ("fallback_cycles", "fallback_cycle_count"), ("stale_inputs", "stale_input_count"),
                        ("rejected_frames", "rejected_frame_count")):
        out[key] = _increments([v[signal] for v in counters], rollover.get(("ECU_COUNTERS", signal))) if counters else None
    out["solver_failures"] = (_increments([v["solver_failure_count"] for _, v in timing_run],
                                          rollover.get(("ECU_TIMING", "solver_failure_count"))) if timing_run else None)
    modes = Counter(int(v["ecu_mode"]) for _, v in status)
    out["mode_counts"] = {ECU_MODES[m] if m < len(ECU_MODES) else str(m): n for m, n in sorted(modes.items())}
    sstat = Counter(int(v["solver_status"]) for _, v in status)
    out["solver_status_counts"] = {SOLVER_STATUS[s] if s < len(SOLVER_STATUS) else str(s): n
                                   for s, n in sorted(sstat.items())}
    out["consecutive_misses_max"] = max((int(v["consecutive_misses"]) for _, v in status), default=None)
    cyc = unwrap_counter([int(v["ecu_cycle"]) for _, v in status], rollover.get(("ECU_STATUS", "ecu_cycle"), 65536))
    out["cycles"] = int(len(status))
    out["ecu_cycle_first"] = int(cyc[0]) if cyc.size else None
    out["ecu_cycle_last"] = int(cyc[-1]) if cyc.size else None
    out["skipped_cycles"] = int(np.sum(np.clip(np.diff(cyc) - 1, 0, None))) if cyc.size >= 2 else 0
    out["solve_series"] = (cyc, np.asarray([v["solve_time"] for _, v in status], dtype=float) * 1000.0)
    return out
