"""`hil analyze`: timing and control KPIs (and plots) from a CAN trace and the DBC.

Everything is rebuilt from the trace: frames are decoded with the DBC and validated with the
same receive checks the ECU and plant use (dbc.codec.Receiver, the frame timestamps as the
clock); state samples, scenario announcements and command pairs are assembled with
dbc.messages. Bad frames (garbled lines, unknown ids, DLC, CRC, counter, range) are counted
per kind, never fatal. The parts live in tools/analysis/ (reading, decoding, timing, control,
text); this module puts them together.

Time bases: bus timing (periods, jitter, latency, bus load) uses the frame timestamps,
relative to the first frame; control KPIs use the plant's simulation time
(VEH_TIME plant_step * plant_dt), which is also right for lockstep runs whose wall-clock
pace is not the simulated one.
"""

import json
import math
import sys
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dbc import limits
from dbc.bus import BITRATE
from dbc.codec import REJECT_KINDS, ContractError, load_contract
from tools import kpi
from tools.analysis.control import CONTROL_KEYS, constraint_checks, control, friction_use
from tools.analysis.decoding import DecodedTrace, bus_to_sim, decode, state_arrays
from tools.analysis.definitions import DEFINITIONS
from tools.analysis.health import minute_series, misses_with_plant_stalls, worst
from tools.analysis.integrity import integrity
from tools.analysis.manoeuvres import is_track, track_kpis
from tools.analysis.reading import GARBLED, READER_ERROR, AnalyzeError, iter_trace, load_truth, read_trace
from tools.analysis.text import format_summary
from tools.analysis.timing import ecu_timing, message_timing

__all__ = ["analyze", "main", "AnalyzeError", "DEFINITIONS", "BAD_FRAME_KINDS", "DecodedTrace", "decode",
           "read_trace", "load_truth", "format_summary"]

BAD_FRAME_KINDS = (GARBLED, READER_ERROR) + REJECT_KINDS
WARMUP_S_DEFAULT = 0.0
SOLVE_LIMIT_MS = limits.ECU_CYCLE_S * 1000.0


def _clean(v):
    """JSON-safe: numpy scalars to Python, NaN/inf to None, arrays dropped by the caller."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items() if not str(k).startswith("_")}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return [_clean(x) for x in v.tolist()]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def _signal_kpis(result: dict, st, decoded) -> None:
    """The KPIs of the state signals alone (no reference needed): a_y, sideslip and its rate, and the
    constraint checks; for traces whose control KPIs come another way (a track) or not at all."""
    beta = kpi.sideslip(st["vx_mps"], st["vy_mps"])
    beta_rate = kpi.rate(st["t"], beta)
    result["ay_max_mps2"] = float(np.max(np.abs(st["ay_mps2"])))
    result["beta_max_deg"] = float(np.max(np.abs(beta))) * 180 / math.pi
    result["beta_rate_max_degps"] = float(np.max(np.abs(beta_rate))) * 180 / math.pi
    result["control"] = {"constraints": constraint_checks(st, decoded, beta, beta_rate)}


def analyze(trace_path, dbc_path=None, truth_path=None, plots_dir=None, warmup_s: float = WARMUP_S_DEFAULT,
            ecu_summary_path=None, key_file=None) -> dict:
    """Analyse one trace. Returns a JSON-ready dict (see DEFINITIONS for every KPI).
    Raises AnalyzeError for a missing or unreadable trace / truth file, ContractError for the DBC."""
    contract = load_contract(str(dbc_path) if dbc_path else None)
    truth = load_truth(truth_path) if truth_path else None
    bad = Counter()
    decoded = decode(iter_trace(trace_path, bad), contract)     # streamed: any length in flat memory
    rejected = decoded.receiver["rejected"]
    kinds = {k: int(bad.get(k, 0)) for k in (GARBLED, READER_ERROR)}
    kinds.update({k: int(rejected.get(k, 0)) for k in REJECT_KINDS})
    duration = decoded.duration_s
    notes = []
    if not decoded.frames:
        notes.append("the trace holds no readable frames")
    if bad.get(READER_ERROR):
        notes.append("the trace reader stopped on a broken record; the rest of the file was not read")

    timing = ecu_timing(decoded, warmup_s, contract)
    messages = message_timing(decoded, contract)
    st = state_arrays(decoded)
    infos = [i for _, i in decoded.scenarios]
    info = infos[0] if infos else None
    if infos and any(i != info for i in infos[1:]) and not is_track(st):
        notes.append("the scenario announcement changes within the trace; KPIs use the first one")

    result = {
        "trace": str(trace_path), "dbc": str(contract.path), "truth": str(truth_path) if truth_path else None,
        "auth": _auth(trace_path, contract, key_file),
        "frames": decoded.frames, "duration_s": duration,
        "bad_frames": int(sum(kinds.values())), "bad_frame_kinds": kinds,
        "lost_frames": int(decoded.receiver["lost_frames"]),
        "accepted_frames": int(sum(decoded.receiver["accepted"].values())),
        "unknown_id_frames": len(decoded.unknown_times),
        "bus_load_pct": 100.0 * decoded.frame_bits / duration / BITRATE if duration > 0 else None,
        "state_samples": 0 if st is None else int(st["t"].size), "duplicate_frames": int(decoded.receiver["duplicates"]),
        "scenario": asdict(info) if info else None,
        "cycles": timing["cycles"], "tail_cycles": timing["tail_cycles"], "tail_fault_cycles": timing["tail_fault_cycles"],
        "deadline_misses": timing["deadline_misses"], "fallback_cycles": timing["fallback_cycles"],
        "period_ms_mean": timing["period_ms_mean"], "period_ms_std": timing["period_ms_std"],
        "period_ms_p99_dev": timing["period_ms_p99_dev"], "period_ms_max_gap": timing["period_ms_max_gap"],
        "latency_ms_p50": timing["latency_ms"]["p50"], "latency_ms_p99": timing["latency_ms"]["p99"],
        "latency_ms_max": timing["latency_ms"]["max"],
        "cycle_latency_ms_p99": timing["cycle_latency_ms"]["p99"], "input_age_ms_p99": timing["input_age_ms"]["p99"],
        "solve_ms_p50": timing["solve_ms"]["p50"], "solve_ms_p99": timing["solve_ms"]["p99"],
        "solve_ms_max": timing["solve_ms"]["max"],
        "timing": {k: v for k, v in timing.items() if k not in ("periods_ms", "solve_series")},
        "messages": messages,
        "control": None, "friction": None,
        "definitions": DEFINITIONS, "notes": notes, "plots": [],
    }
    trust = integrity(decoded)
    result.update(integrity=trust["integrity"], kpis_trusted=trust["kpis_trusted"], integrity_evidence=trust["evidence"])
    if trust["note"]:
        notes.insert(0, trust["note"])
    for key in CONTROL_KEYS:
        result[key] = None
    ctrl = None
    track = track_kpis(decoded, st) if is_track(st) else None
    result["track"] = track
    ecu_health = _ecu_health(ecu_summary_path)
    result["health"] = minute_series(decoded, st, contract.rollover, ecu_health)
    result["health_worst"] = {k: worst(result["health"], k) for k in
                              ("deadline_misses", "period_ms_p99_dev", "latency_ms_p99", "solve_ms_p99")}
    result["stalls"] = misses_with_plant_stalls(decoded, st)
    if st is None:
        notes.append("no complete VEH_* state sample in the trace: no control KPIs")
    elif track is not None:
        notes.append(f"a track of {track['segments']} local frames: control KPIs per manoeuvre (under 'track'); "
                     "dtc_m is the smallest, overshoot_pct the largest, collision any")
        notes.extend(track["notes"])
        _signal_kpis(result, st, decoded)
        result["dtc_m"] = track["dtc_m"]["min"]
        result["collision"] = track["collisions"] > 0
        result["overshoot_pct"] = track["overshoot_pct"]["max"]
        result["manoeuvres"], result["collisions"] = track["manoeuvres"], track["collisions"]
    elif info is None:
        notes.append("no complete SCN_INFO/SCN_REF/SCN_LEAD/SCN_BRAKE announcement in the trace: the control KPIs "
                     "(reference, DTC, step response) need the SCN frames; timing and signal KPIs only")
        _signal_kpis(result, st, decoded)
    else:
        ctrl = control(decoded, info, truth, st)
        for key in CONTROL_KEYS:
            result[key] = ctrl[key]
        result["wheel_lock_events"] = ctrl["wheel_lock"]["total_events"]   # slip > 0.5 for >= 50 ms above 2 m/s
        result["control"] = ctrl
        notes.extend(ctrl["notes"])
    friction = friction_use(st, info, truth)
    result["friction"] = friction
    if friction["gg"] is not None:
        result["gg_max"] = friction["gg"]["max"]
    if friction["kamm"] is not None:
        result["kamm_max"] = {w: v["max"] for w, v in friction["kamm"].items()}
    if truth is None:
        notes.append("no truth CSV (--truth): no Kamm-circle KPIs; g-g from the bus accelerations")
    elif friction["kamm"] is None:
        notes.append("truth CSV has no per-wheel fx/fy/fz columns: no Kamm-circle KPIs")
    if plots_dir:
        try:
            result["plots"], plot_notes = make_plots(Path(plots_dir), decoded, st, info, ctrl, friction, timing,
                                                     track, result["health"])
        except OSError as exc:
            raise AnalyzeError(f"cannot write plots to {plots_dir}: {exc.strerror or exc}") from None
        notes.extend(plot_notes)
    return _clean(result)


def _ecu_health(path) -> list | None:
    """The per-minute series of the ECU's summary JSON (ecu run --summary), if given."""
    if not path:
        return None
    try:
        return json.loads(Path(path).read_text()).get("health")
    except (OSError, ValueError) as exc:
        raise AnalyzeError(f"cannot read the ECU summary {path}: {exc}; pass the JSON `ecu run --summary` wrote") from None


def make_plots(out, decoded, st, info, ctrl, friction, timing, track=None, health=None):
    from tools import plots, plots_endurance
    out.mkdir(parents=True, exist_ok=True)
    written, notes = [], []
    t_trig = ctrl["t_trigger_s"] if ctrl else None
    if st is not None and ctrl is not None:
        s = ctrl["_series"]
        written.append(plots.tracking(out / "tracking.png", st["t"], st["y_m"], s["y_ref"], st["yaw_rad"],
                                      s["psi_ref"], st["yaw_rate_radps"], s["r_ref"], t_trig))
        written.append(plots.path(out / "path.png", st["x_m"], st["y_m"], st["yaw_rad"], s["y_ref"], info,
                                  s["dtc_index"], ctrl["dtc_m"], ctrl["collision"]))
    elif st is not None and track is None:
        notes.append("tracking and path plots skipped: no scenario (SCN_*) frames, so no reference or lead")
    if st is not None:
        cmds = decoded.commands
        tc = bus_to_sim(st, np.asarray([t for t, _ in cmds], dtype=float)) if cmds else np.array([])
        swa_cmd = np.degrees([c.road_wheel_angle_cmd_rad for _, c in cmds]) * limits.STEERING_RATIO
        tb_cmd = np.array([c.brake_torque_cmd_nm for _, c in cmds], dtype=float).reshape(-1, 4).T
        written.append(plots.actuators(out / "actuators.png", tc, swa_cmd, st["t"],
                                       np.degrees(st["road_wheel_angle_rad"]) * limits.STEERING_RATIO,
                                       tb_cmd, st["brake_torque_nm"].T,
                                       math.degrees(limits.STEERING_WHEEL_ANGLE_MAX_RAD), limits.BRAKE_TORQUE_MAX_NM,
                                       t_trig))
    if friction.get("_gg_series") is not None:
        ax, ay, mu = friction["_gg_series"]
        written.append(plots.gg_diagram(out / "gg.png", ax, ay, mu, limits.GRAVITY_MPS2, friction["gg_source"]))
    if friction.get("_kamm_series"):
        written.append(plots.kamm_circles(out / "kamm.png", friction["_kamm_series"]))
    else:
        notes.append("Kamm-circle plot skipped: needs per-wheel forces from the plant truth CSV (--truth)")
    cyc, solve = timing["solve_series"]
    if len(cyc):
        written.append(plots.solve_time(out / "solve_time.png", cyc, solve, SOLVE_LIMIT_MS))
    if track is not None:
        written.append(plots_endurance.manoeuvres(out / "manoeuvres.png", track["list"]))
    if health:
        written.append(plots_endurance.health(out / "health.png", health))
    if len(timing["periods_ms"]):
        written.append(plots.period_histogram(out / "command_period.png", timing["periods_ms"],
                                              limits.ECU_CYCLE_S * 1000.0))
    return [str(p) for p in written], notes


def _auth(trace_path, contract, key_file):
    """With a key (--key-file, or HIL_SECOC_KEY_FILE): the authentication of the run (tools/analysis/auth.py),
    on a second streamed pass over the trace."""
    from dbc import secoc
    key = secoc.key_from(key_file)
    if key is None:
        return None
    from tools.analysis.auth import auth_check
    return auth_check(iter_trace(trace_path, Counter()), contract, key)


def main(args) -> int:
    from dbc.secoc import KeyFileError
    try:
        result = analyze(args.trace, getattr(args, "dbc", None), getattr(args, "truth", None),
                         getattr(args, "plots", None), warmup_s=float(getattr(args, "warmup", None) or 0.0),
                         ecu_summary_path=getattr(args, "ecu_summary", None), key_file=getattr(args, "key_file", None))
    except (AnalyzeError, ContractError, KeyFileError) as exc:
        print(f"hil analyze: {exc}", file=sys.stderr)
        return 2
    if result["accepted_frames"] == 0:
        print(f"hil analyze: {args.trace} holds no frame of the DBC's messages that passes the receive checks "
              f"({result['frames']} frames read, {result['bad_frames']} bad); is it a trace of this bus and this DBC?",
              file=sys.stderr)
        return 1
    if getattr(args, "json", False):
        print(json.dumps(result, indent=2))
    else:
        print(format_summary(result))
    return 0
