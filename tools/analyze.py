"""`hil analyze`: timing and control KPIs (and plots) from a CAN trace and the DBC.

Everything is rebuilt from the trace: frames are decoded with the DBC and validated with the
same receive checks the ECU and plant use (dbc.codec.Receiver, the frame timestamps as the
clock); state samples, scenario announcements and command pairs are assembled with
dbc.messages. Bad frames (garbled lines, unknown ids, DLC, CRC, counter, range) are counted
per kind, never fatal.

Time bases: bus timing (periods, jitter, latency, bus load) uses the frame timestamps,
relative to the first frame; control KPIs use the plant's simulation time
(VEH_TIME plant_step * plant_dt), which is also right for lockstep runs whose wall-clock
pace is not the simulated one.
"""

import csv
import gzip
import io
import json
import math
import re
import sys
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import can
import numpy as np

from dbc import limits
from dbc.bus import BITRATE
from dbc.codec import REJECT_KINDS, ContractError, Receiver, load_contract
from dbc.messages import ECU_MODES, SOLVER_STATUS, command_assembler, scenario_assembler, state_assembler
from dbc.reference import lane_change_reference
from tools import kpi
from tools.dbc_report import frame_bits_worst_case

# Bad-frame kinds of the reader, before the receive checks (whose kinds are REJECT_KINDS).
GARBLED = "garbled_line"          # a .log line that is not a candump -L frame
READER_ERROR = "reader_error"     # the python-can reader of a binary/other format raised; rest unread
BAD_FRAME_KINDS = (GARBLED, READER_ERROR) + REJECT_KINDS

# candump -L line: "(1700000000.123456) vcan0 123#0011223344556677" (hil record / python-can's
# canutils writer add " R" or " T"). Also accepted: 8-digit extended ids, remote "#R[dlc]",
# CAN FD "##<flags><data>"; the receive checks then reject what the DBC does not define.
CANDUMP_LINE = re.compile(
    r"^\(\s*\d+(?:\.\d*)?\)\s+\S+\s+(?:[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
    r"#(?:(?:[0-9A-Fa-f]{2}){0,8}|R\d{0,2}|#[0-9A-Fa-f](?:[0-9A-Fa-f]{2}){0,64})(?:\s+[RTrt])?$")

WARMUP_S_DEFAULT = 0.0
SOLVE_LIMIT_MS = limits.ECU_CYCLE_S * 1000.0

DEFINITIONS = {
    "time_base": "control KPIs on plant simulation time (plant_step * plant_dt); bus timing on frame timestamps",
    "window": "control KPIs from the lane-change trigger (first sample with CG x >= trigger_x) to the end of the trace",
    "overshoot_pct": "M_p = max(0, max(y) - y_final) / |y_final - y_trigger| * 100, y_final = last y (MATLAB stepinfo)",
    "overshoot_vs_ref_pct": "as overshoot_pct but with the reference's final value as y_final",
    "rise_s": "T_r: first reach of 90 % minus first reach of 10 % of the step y_trigger -> y_final",
    "settling_s": "T_s: from the trigger until |y - y_final| stays within 2 % of the step for good",
    "y_rms_m/psi_rms_rad/r_rms_radps": "sqrt(mean(e^2)) of y - y_ref, wrap(yaw - psi_ref), r - r_ref; reference "
                                       "rebuilt with dbc.reference.lane_change_reference at the measured x and vx",
    "*_nrmse_pct": "RMS / max|reference| * 100 over the same window",
    "dtc_m": "lateral distance lead left-rear corner -> SV right-front corner when that corner reaches the lead's "
             "rear x; 0 on any footprint overlap (SV: width 1.8 m, CG-front 1.95 m, CG-rear 2.65 m, yaw-oriented)",
    "d_off_m": "y_ref - y at the last sample",
    "wheel_lock_events": "per wheel (fl, fr, rl, rr): runs of slip 1 - omega r / vx > 0.5 lasting >= 50 ms at vx > 2 m/s "
                         "(tools.kpi.wheel_lock; omega from VEH_WHEEL, r 0.31 m); control.wheel_lock has the times",
    "ay_max_mps2": "max |a_y| of VEH_STEER_ACC over the whole trace",
    "beta": "beta = atan(vy / vx); beta rate by central differences on simulation time",
    "period_ms_*": "ECU_STEER_CMD to ECU_STEER_CMD on frame timestamps after the warm-up; p99_dev = p99 |period - 35 ms|",
    "latency_ms_*": "command (ECU_STEER_CMD completing a command pair) minus the latest complete state sample before it",
    "deadline_misses/fallback_cycles": "sum of the increments of the ECU_COUNTERS counters over the trace "
                                       "(= last - first while they do not saturate)",
    "jitter_ms_p99": "per message, p99 |period - DBC cycle time|",
    "bus_load_pct": "frames x worst-case stuffed bits (tools.dbc_report.frame_bits_worst_case) / duration / 500 kbit/s",
}


class AnalyzeError(Exception):
    """A file cannot be read; one line for the user."""


# ---------------------------------------------------------------------------------------------
# reading

def _open_text(path: Path):
    if path.suffix.lower() == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def _is_candump_text(path: Path) -> bool:
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes[-1:] == [".log"] or suffixes[-2:] == [".log", ".gz"]:
        return True
    known = {".asc", ".blf", ".csv", ".db", ".mf4", ".trc", ".gz"}
    if suffixes and suffixes[-1] in known:
        return False
    try:                                          # no known extension: sniff for candump lines
        with _open_text(path) as f:
            for _, line in zip(range(50), f):
                if CANDUMP_LINE.match(line.strip()):
                    return True
    except (OSError, UnicodeError, EOFError):
        return False
    return False


def read_trace(path) -> tuple[list, Counter]:
    """All frames of a trace (in file order) and the bad-line counts of the reader."""
    path = Path(path)
    if not path.is_file():
        raise AnalyzeError(f"trace not found: {path}")
    bad = Counter()
    frames = []
    if _is_candump_text(path):
        # Pre-filter the lines ourselves: python-can's CanutilsLogReader aborts (raises) on the
        # first malformed line, and a candump trace cut by Ctrl-C or with noise must still be
        # analysed. Good lines go through the library reader; bad ones are counted.
        good = []
        try:
            with _open_text(path) as f:
                for line in f:
                    text = line.strip()
                    if not text:
                        continue
                    if CANDUMP_LINE.match(text):
                        good.append(text)
                    else:
                        bad[GARBLED] += 1
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            raise AnalyzeError(f"cannot read trace {path}: {exc}") from None
        reader = can.CanutilsLogReader(io.StringIO("\n".join(good) + "\n"))
        frames.extend(_safe_iter(reader, bad))
        return frames, bad
    try:
        reader = can.LogReader(str(path))
    except ValueError as exc:
        raise AnalyzeError(f"cannot read trace {path}: {exc}") from None
    except OSError as exc:
        raise AnalyzeError(f"cannot read trace {path}: {exc.strerror or exc}") from None
    except Exception as exc:  # the binary readers raise their own parse errors on a broken header
        raise AnalyzeError(f"cannot read trace {path}: {type(exc).__name__}: {exc}") from None
    frames.extend(_safe_iter(reader, bad))
    try:
        reader.stop()
    except Exception:
        pass
    return frames, bad


def _safe_iter(reader, bad: Counter):
    """Iterate a python-can reader; a reader exception ends the read and is counted."""
    it = iter(reader)
    while True:
        try:
            msg = next(it)
        except StopIteration:
            return
        except Exception:
            bad[READER_ERROR] += 1
            return
        yield msg


def load_truth(path) -> dict:
    """Plant ground-truth CSV -> {lower-case column name: float array}.

    Used columns (any that exist): a time column (time_s, t_s, sim_time_s, time, t); per wheel
    w in fl/fr/rl/rr the forces fx_w_n, fy_w_n, fz_w_n (also fx_w / w_fx / fxw); optional mu_w or
    mu; accelerations ax_mps2/ay_mps2 (or ax/ay). Non-numeric cells become NaN.
    """
    path = Path(path)
    if not path.is_file():
        raise AnalyzeError(f"truth CSV not found: {path}")
    try:
        with open(path, newline="", encoding="utf-8", errors="replace") as f:
            rows = list(csv.reader(row for row in f if not row.lstrip().startswith("#")))
    except OSError as exc:
        raise AnalyzeError(f"cannot read truth CSV {path}: {exc.strerror or exc}") from None
    if not rows:
        raise AnalyzeError(f"truth CSV {path} is empty")
    header = [h.strip().lower() for h in rows[0]]
    data = {}
    for j, name in enumerate(header):
        col = []
        for row in rows[1:]:
            try:
                col.append(float(row[j]))
            except (IndexError, ValueError):
                col.append(math.nan)
        data[name] = np.asarray(col, dtype=float)
    return data


def _truth_column(truth: dict, *names):
    for n in names:
        if n in truth:
            return truth[n]
    return None


def truth_wheels(truth: dict, mu_default: float) -> dict:
    """{wheel: (fx, fy, fz, mu)} for the wheels whose three forces the truth CSV has."""
    wheels = {}
    for w in limits.WHEELS:
        comps = []
        for c in "xyz":
            comps.append(_truth_column(truth, f"f{c}_{w}_n", f"f{c}_{w}", f"{w}_f{c}_n", f"{w}_f{c}", f"f{c}{w}"))
        if any(v is None for v in comps):
            continue
        mu = _truth_column(truth, f"mu_{w}", "mu")
        wheels[w] = (*comps, mu if mu is not None else np.full_like(comps[0], mu_default))
    return wheels


# ---------------------------------------------------------------------------------------------
# decoding

def _pct(v, q):
    v = np.asarray(v, dtype=float)
    return float(np.percentile(v, q)) if v.size else None


def _stat(v, scale=1.0) -> dict:
    v = np.asarray(v, dtype=float) * scale
    if v.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p99": None, "max": None}
    return {"n": int(v.size), "mean": float(v.mean()), "p50": _pct(v, 50), "p99": _pct(v, 99), "max": float(v.max())}


def _unwrap_counter(values, modulo):
    v = np.asarray(values, dtype=np.int64)
    if v.size == 0:
        return v
    d = np.diff(v) % modulo
    return np.concatenate([[v[0]], v[0] + np.cumsum(d)])


def decode(frames, contract) -> dict:
    """Validate and decode every frame; assemble state samples, scenario and commands."""
    t0 = None
    for msg in frames:
        if msg.timestamp is not None:
            t0 = msg.timestamp
            break
    t0 = t0 or 0.0
    receiver = Receiver(contract, clock=lambda: 0.0)
    states, scenarios, commands = state_assembler(), scenario_assembler(), command_assembler()
    out = {"t0": t0, "frame_times": {}, "unknown_times": [], "frame_bits": 0.0, "t_first": None, "t_last": None,
           "states": [], "scenarios": [], "commands": [], "status": [], "counters": [], "timing": [], "ecu_ref": []}
    by_id = contract.by_id
    for msg in frames:
        t = (msg.timestamp or 0.0) - t0
        out["t_first"] = t if out["t_first"] is None else min(out["t_first"], t)
        out["t_last"] = t if out["t_last"] is None else max(out["t_last"], t)
        if not msg.is_error_frame:
            out["frame_bits"] += frame_bits_worst_case(len(msg.data or b""), msg.is_extended_id)
        spec = by_id.get(msg.arbitration_id)
        if spec is not None and not msg.is_extended_id and not msg.is_error_frame and not msg.is_remote_frame:
            out["frame_times"].setdefault(spec.name, []).append(t)
        else:
            out["unknown_times"].append(t)
        accepted = receiver.feed(msg, now=t)
        if accepted is None:
            continue
        name, values, counter = accepted
        sample = states.feed(name, values, counter)
        if sample is not None:
            out["states"].append((t, sample))
        info = scenarios.feed(name, values, counter)
        if info is not None:
            out["scenarios"].append((t, info))
        cmd = commands.feed(name, values, counter)
        if cmd is not None:
            out["commands"].append((t, cmd))
        if name == "ECU_STATUS":
            out["status"].append((t, values))
        elif name == "ECU_COUNTERS":
            out["counters"].append((t, values))
        elif name == "ECU_TIMING":
            out["timing"].append((t, values))
        elif name == "ECU_REF":
            out["ecu_ref"].append((t, values))
    out["receiver"] = receiver.stats()
    return out


# ---------------------------------------------------------------------------------------------
# timing

def message_timing(decoded, contract) -> dict:
    duration = (decoded["t_last"] or 0.0) - (decoded["t_first"] or 0.0)
    result = {}
    for spec in sorted(contract.specs.values(), key=lambda s: s.frame_id):
        ts = np.asarray(decoded["frame_times"].get(spec.name, []), dtype=float)
        expected = spec.cycle_time_s * 1000.0 if spec.cycle_time_s else None
        entry = {"id": f"0x{spec.frame_id:03X}", "count": int(ts.size), "expected_ms": expected, "period_ms_mean": None,
                 "jitter_ms_std": None, "jitter_ms_p99": None, "max_gap_ms": None,
                 "bus_load_pct": (100.0 * ts.size * frame_bits_worst_case(spec.length) / duration / BITRATE)
                 if duration > 0 else None}
        if ts.size >= 2:
            d = np.diff(ts) * 1000.0
            nominal = expected if expected else float(d.mean())
            entry.update(period_ms_mean=float(d.mean()), jitter_ms_std=float(d.std()),
                         jitter_ms_p99=_pct(np.abs(d - nominal), 99), max_gap_ms=float(d.max()))
        result[spec.name] = entry
    return result


def _increments(values) -> int:
    v = np.asarray(values, dtype=float)
    return int(np.sum(np.clip(np.diff(v), 0, None))) if v.size >= 2 else 0


def ecu_timing(decoded, warmup_s: float) -> dict:
    steer_t = np.asarray(decoded["frame_times"].get("ECU_STEER_CMD", []), dtype=float)
    t_start = steer_t[0] + warmup_s if steer_t.size else 0.0
    nominal_ms = limits.ECU_CYCLE_S * 1000.0
    kept = steer_t[steer_t >= t_start] if steer_t.size else steer_t
    periods = np.diff(kept) * 1000.0
    out = {"warmup_s": warmup_s, "command_frames": int(steer_t.size), "periods_ms": periods,
           "period_ms_mean": float(periods.mean()) if periods.size else None,
           "period_ms_std": float(periods.std()) if periods.size else None,
           "period_ms_p99_dev": _pct(np.abs(periods - nominal_ms), 99),
           "period_ms_max_gap": float(periods.max()) if periods.size else None}
    # state -> command latency
    st = np.asarray([t for t, _ in decoded["states"]], dtype=float)
    ct = np.asarray([t for t, _ in decoded["commands"] if t >= t_start], dtype=float)
    lat = np.array([])
    if st.size and ct.size:
        idx = np.searchsorted(st, ct, side="right") - 1
        ok = idx >= 0
        lat = (ct[ok] - st[idx[ok]]) * 1000.0
    out["latency_ms"] = _stat(lat)
    # ECU-reported
    status = [(t, v) for t, v in decoded["status"]]
    status_kept = [(t, v) for t, v in status if t >= t_start]
    solve = np.asarray([v["solve_time"] for _, v in status_kept], dtype=float)
    out["solve_ms"] = _stat(solve, 1000.0)
    out["qp_iterations"] = _stat([v["qp_iterations"] for _, v in status_kept])
    out["sqp_iterations"] = _stat([v["sqp_iterations"] for _, v in status_kept])
    timing_kept = [v for t, v in decoded["timing"] if t >= t_start]
    out["cycle_latency_ms"] = _stat([v["cycle_latency"] for v in timing_kept], 1000.0)
    out["input_age_ms"] = _stat([v["input_age"] for v in timing_kept], 1000.0)
    out["wakeup_lateness_ms"] = _stat([v["wakeup_lateness"] for v in timing_kept], 1000.0)
    out["max_lateness_ms"] = (decoded["timing"][-1][1]["max_lateness"] * 1000.0) if decoded["timing"] else None
    # counters and modes over the whole trace
    counters = [v for _, v in decoded["counters"]]
    for key, signal in (("deadline_misses", "deadline_miss_count"), ("overruns", "overrun_count"),
                        ("fallback_cycles", "fallback_cycle_count"), ("stale_inputs", "stale_input_count"),
                        ("rejected_frames", "rejected_frame_count")):
        out[key] = _increments([v[signal] for v in counters]) if counters else None
    out["solver_failures"] = _increments([v["solver_failure_count"] for _, v in decoded["timing"]]) \
        if decoded["timing"] else None
    modes = Counter(int(v["ecu_mode"]) for _, v in status)
    out["mode_counts"] = {ECU_MODES[m] if m < len(ECU_MODES) else str(m): n for m, n in sorted(modes.items())}
    sstat = Counter(int(v["solver_status"]) for _, v in status)
    out["solver_status_counts"] = {SOLVER_STATUS[s] if s < len(SOLVER_STATUS) else str(s): n
                                   for s, n in sorted(sstat.items())}
    out["consecutive_misses_max"] = max((int(v["consecutive_misses"]) for _, v in status), default=None)
    cyc = _unwrap_counter([int(v["ecu_cycle"]) for _, v in status], 65536)
    out["cycles"] = int(len(status))
    out["ecu_cycle_first"] = int(cyc[0]) if cyc.size else None
    out["ecu_cycle_last"] = int(cyc[-1]) if cyc.size else None
    out["skipped_cycles"] = int(np.sum(np.clip(np.diff(cyc) - 1, 0, None))) if cyc.size >= 2 else 0
    out["solve_series"] = (cyc, np.asarray([v["solve_time"] for _, v in status], dtype=float) * 1000.0)
    return out


# ---------------------------------------------------------------------------------------------
# control

def state_arrays(decoded) -> dict | None:
    """Arrays of the state samples, one per plant step, sorted by simulation time."""
    samples = decoded["states"]
    if not samples:
        return None
    seen, rows = set(), []
    for t, s in samples:
        if s.plant_step in seen:
            continue
        seen.add(s.plant_step)
        rows.append((t, s))
    rows.sort(key=lambda r: r[1].sim_time_s)
    s = [r[1] for r in rows]
    a = {"t_bus": np.array([r[0] for r in rows]), "t": np.array([v.sim_time_s for v in s])}
    for key in ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps", "road_wheel_angle_rad", "ax_mps2",
                "ay_mps2", "drive_torque_nm"):
        a[key] = np.array([getattr(v, key) for v in s], dtype=float)
    a["brake_torque_nm"] = np.array([v.brake_torque_nm for v in s], dtype=float).reshape(-1, 4)
    a["wheel_speed_radps"] = np.array([v.wheel_speed_radps for v in s], dtype=float).reshape(-1, 4)
    a["yaw_rad"] = np.unwrap(a["yaw_rad"])
    return a


def _bus_to_sim(st, t_bus):
    """Map bus times to simulation time through the state samples (monotone in both)."""
    order = np.argsort(st["t_bus"])
    return np.interp(t_bus, st["t_bus"][order], st["t"][order])


def constraint_checks(st, decoded, beta, beta_rate) -> dict:
    swa_act = np.abs(st["road_wheel_angle_rad"]) * limits.STEERING_RATIO
    cmds = [c for _, c in decoded["commands"]]
    swa_cmd = np.abs(np.array([c.road_wheel_angle_cmd_rad for c in cmds], dtype=float)) * limits.STEERING_RATIO
    tb_cmd = np.array([c.brake_torque_cmd_nm for c in cmds], dtype=float).reshape(-1, 4)

    def check(values, limit, unit_scale=1.0):
        v = np.abs(np.asarray(values, dtype=float))
        return {"limit": limit * unit_scale, "max": float(v.max()) * unit_scale if v.size else None,
                "samples_over": int(np.sum(v > limit * (1 + 1e-9))), "samples": int(v.size)}

    deg = 180.0 / math.pi
    out = {"beta_deg": check(beta, limits.SIDESLIP_MAX_RAD, deg),
           "beta_rate_degps": check(beta_rate, limits.SIDESLIP_RATE_MAX_RADPS, deg),
           "swa_actual_deg": check(swa_act, limits.STEERING_WHEEL_ANGLE_MAX_RAD, deg),
           "swa_cmd_deg": check(swa_cmd, limits.STEERING_WHEEL_ANGLE_MAX_RAD, deg)}
    for i, w in enumerate(limits.WHEELS):
        out[f"brake_cmd_{w}_nm"] = check(tb_cmd[:, i], limits.BRAKE_TORQUE_MAX_NM[i])
        out[f"brake_actual_{w}_nm"] = check(st["brake_torque_nm"][:, i], limits.BRAKE_TORQUE_MAX_NM[i])
    out["violations"] = int(sum(v["samples_over"] for v in out.values()))
    return out


def control(decoded, info, truth, st) -> dict:
    """Control KPIs from the state samples and the announced scenario."""
    t, x, y, yaw, vx = st["t"], st["x_m"], st["y_m"], st["yaw_rad"], st["vx_mps"]
    y_ref, psi_ref, r_ref = lane_change_reference(x, vx, info.ref_amplitude_m, info.ref_slope_per_m,
                                                  info.ref_inflection_x_m)
    notes = []
    after = np.flatnonzero(x >= info.trigger_x_m)
    if after.size == 0:
        notes.append("the SV never reached trigger_x: no lane change in the trace")
        k0 = 0
        t_trigger = None
    else:
        k0 = int(after[0])
        if k0 == 0:
            notes.append("trace starts after the trigger: step KPIs from the first sample")
            t_trigger = float(t[0])
        else:
            frac = (info.trigger_x_m - x[k0 - 1]) / (x[k0] - x[k0 - 1]) if x[k0] != x[k0 - 1] else 1.0
            t_trigger = float(t[k0 - 1] + frac * (t[k0] - t[k0 - 1]))
    w = slice(k0, None)
    tw, yw = t[w], y[w]
    step = kpi.step_response_kpis(tw, yw, y_final=float(yw[-1])) if tw.size >= 2 else {}
    step_ref = kpi.step_response_kpis(tw, yw, y_final=float(y_ref[-1]), y_initial=float(yw[0])) \
        if tw.size >= 2 else {}
    e_y, e_psi, e_r = y - y_ref, kpi.wrap_angle(yaw - psi_ref), st["yaw_rate_radps"] - r_ref
    if info.lead_length_m > 0 and info.lead_width_m > 0:
        dtc = kpi.distance_to_collision(x, y, yaw, info.lead_rear_x_m, info.lead_center_y_m, info.lead_length_m,
                                        info.lead_width_m)
    else:
        dtc = {"dtc_m": None, "collision": False, "dtc_raw_m": None, "passed": True}
        notes.append("the scenario announces no lead vehicle (zero length or width): no DTC")
    if not dtc["passed"] and not dtc["collision"]:
        notes.append("the SV's right-front corner never passed the lead's rear within the trace: no DTC")
    beta = kpi.sideslip(vx, st["vy_mps"])
    beta_rate = kpi.rate(t, beta)
    deg = 180.0 / math.pi
    out = {
        "t_trigger_s": t_trigger,
        "overshoot_pct": step.get("overshoot_pct"), "settling_s": step.get("settling_s"), "rise_s": step.get("rise_s"),
        "peak_time_s": step.get("peak_time_s"), "y_final_m": step.get("y_final"),
        "overshoot_vs_ref_pct": step_ref.get("overshoot_pct"),
        "y_rms_m": kpi.rms(e_y[w]), "psi_rms_rad": kpi.rms(e_psi[w]), "r_rms_radps": kpi.rms(e_r[w]),
        "y_nrmse_pct": kpi.nrmse_pct(y[w], y_ref[w]),
        "psi_nrmse_pct": kpi.rms(e_psi[w]) / float(np.max(np.abs(psi_ref[w]))) * 100.0
        if np.max(np.abs(psi_ref[w])) > 0 else None,
        "r_nrmse_pct": kpi.nrmse_pct(st["yaw_rate_radps"][w], r_ref[w]),
        "dtc_m": dtc["dtc_m"], "collision": bool(dtc["collision"]), "dtc_raw_m": dtc["dtc_raw_m"],
        "d_off_m": float(y_ref[-1] - y[-1]),
        "ay_max_mps2": float(np.max(np.abs(st["ay_mps2"]))),
        "beta_max_deg": float(np.max(np.abs(beta))) * deg,
        "beta_rate_max_degps": float(np.max(np.abs(beta_rate))) * deg,
        "constraints": constraint_checks(st, decoded, beta, beta_rate),
        "wheel_lock": kpi.wheel_lock(t, vx, st["wheel_speed_radps"]),
        "notes": notes,
        "_series": {"y_ref": y_ref, "psi_ref": psi_ref, "r_ref": r_ref, "beta": beta},
    }
    # what the ECU says it tracked, against the rebuilt reference at the latest state before it
    if decoded["ecu_ref"]:
        tb = np.asarray([t for t, _ in decoded["ecu_ref"]])
        order = np.argsort(st["t_bus"])
        idx = np.searchsorted(st["t_bus"][order], tb, side="right") - 1
        ok = idx >= 0
        if ok.any():
            yr_ecu = np.asarray([v["y_ref"] for _, v in decoded["ecu_ref"]])[ok]
            out["ecu_ref_y_dev_max_m"] = float(np.max(np.abs(yr_ecu - y_ref[order][idx[ok]])))
    return out


def friction_use(st, info, truth) -> dict:
    mu = info.mu_nominal if info is not None else 1.0
    out = {"gg": None, "kamm": None, "gg_source": None}
    ax = ay = None
    if truth:
        ax = _truth_column(truth, "ax_mps2", "ax", "a_x_mps2", "a_x")
        ay = _truth_column(truth, "ay_mps2", "ay", "a_y_mps2", "a_y")
        if ax is not None and ay is not None:
            out["gg_source"] = "truth"
    if out["gg_source"] is None and st is not None:
        ax, ay = st["ax_mps2"], st["ay_mps2"]
        out["gg_source"] = "bus"
    if out["gg_source"]:
        out["gg"] = kpi.utilisation_summary(kpi.gg_utilisation(ax, ay, mu, limits.GRAVITY_MPS2))
        out["gg"]["mu"] = mu
        out["_gg_series"] = (ax, ay, mu)
    if truth:
        wheels = truth_wheels(truth, mu)
        if wheels:
            out["kamm"] = {w: kpi.utilisation_summary(kpi.kamm_utilisation(*v)) for w, v in wheels.items()}
            out["_kamm_series"] = wheels
    return out


# ---------------------------------------------------------------------------------------------
# the whole analysis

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


CONTROL_KEYS = ("dtc_m", "collision", "overshoot_pct", "settling_s", "rise_s", "y_rms_m", "y_nrmse_pct", "psi_rms_rad",
                "psi_nrmse_pct", "r_rms_radps", "r_nrmse_pct", "d_off_m", "ay_max_mps2", "beta_max_deg",
                "beta_rate_max_degps", "overshoot_vs_ref_pct")
# wheel_lock_events: top-level count of kpi.wheel_lock events (slip > 0.5 for >= 50 ms above 2 m/s)


def analyze(trace_path, dbc_path=None, truth_path=None, plots_dir=None, warmup_s: float = WARMUP_S_DEFAULT) -> dict:
    """Analyse one trace. Returns a JSON-ready dict (see DEFINITIONS for every KPI).
    Raises AnalyzeError for a missing or unreadable trace / truth file, ContractError for the DBC."""
    contract = load_contract(str(dbc_path) if dbc_path else None)
    frames, bad = read_trace(trace_path)
    truth = load_truth(truth_path) if truth_path else None
    decoded = decode(frames, contract)
    rejected = decoded["receiver"]["rejected"]
    kinds = {k: int(bad.get(k, 0)) for k in (GARBLED, READER_ERROR)}
    kinds.update({k: int(rejected.get(k, 0)) for k in REJECT_KINDS})
    duration = (decoded["t_last"] or 0.0) - (decoded["t_first"] or 0.0)
    notes = []
    if not frames:
        notes.append("the trace holds no readable frames")
    if bad.get(READER_ERROR):
        notes.append("the trace reader stopped on a broken record; the rest of the file was not read")

    timing = ecu_timing(decoded, warmup_s)
    messages = message_timing(decoded, contract)
    st = state_arrays(decoded)
    infos = [i for _, i in decoded["scenarios"]]
    info = infos[0] if infos else None
    if infos and any(i != info for i in infos[1:]):
        notes.append("the scenario announcement changes within the trace; KPIs use the first one")

    result = {
        "trace": str(trace_path), "dbc": str(contract.path), "truth": str(truth_path) if truth_path else None,
        "frames": len(frames), "duration_s": duration,
        "bad_frames": int(sum(kinds.values())), "bad_frame_kinds": kinds,
        "lost_frames": int(decoded["receiver"]["lost_frames"]),
        "unknown_id_frames": len(decoded["unknown_times"]),
        "bus_load_pct": 100.0 * decoded["frame_bits"] / duration / BITRATE if duration > 0 else None,
        "state_samples": 0 if st is None else int(st["t"].size),
        "scenario": asdict(info) if info else None,
        "cycles": timing["cycles"],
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
    for key in CONTROL_KEYS:
        result[key] = None
    ctrl = None
    if st is None:
        notes.append("no complete VEH_* state sample in the trace: no control KPIs")
    elif info is None:
        notes.append("no complete SCN_INFO/SCN_REF/SCN_LEAD/SCN_BRAKE announcement in the trace: the control KPIs "
                     "(reference, DTC, step response) need the SCN frames; timing and signal KPIs only")
        beta = kpi.sideslip(st["vx_mps"], st["vy_mps"])
        beta_rate = kpi.rate(st["t"], beta)
        result["ay_max_mps2"] = float(np.max(np.abs(st["ay_mps2"])))
        result["beta_max_deg"] = float(np.max(np.abs(beta))) * 180 / math.pi
        result["beta_rate_max_degps"] = float(np.max(np.abs(beta_rate))) * 180 / math.pi
        result["control"] = {"constraints": constraint_checks(st, decoded, beta, beta_rate)}
    else:
        ctrl = control(decoded, info, truth, st)
        for key in CONTROL_KEYS:
            result[key] = ctrl[key]
        result["wheel_lock_events"] = ctrl["wheel_lock"]["total_events"]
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
            result["plots"], plot_notes = make_plots(Path(plots_dir), decoded, st, info, ctrl, friction, timing)
        except OSError as exc:
            raise AnalyzeError(f"cannot write plots to {plots_dir}: {exc.strerror or exc}") from None
        notes.extend(plot_notes)
    return _clean(result)


def make_plots(out, decoded, st, info, ctrl, friction, timing):
    from tools import plots
    out.mkdir(parents=True, exist_ok=True)
    written, notes = [], []
    t_trig = ctrl["t_trigger_s"] if ctrl else None
    if st is not None and ctrl is not None:
        s = ctrl["_series"]
        written.append(plots.tracking(out / "tracking.png", st["t"], st["y_m"], s["y_ref"], st["yaw_rad"],
                                      s["psi_ref"], st["yaw_rate_radps"], s["r_ref"], t_trig))
    elif st is not None:
        notes.append("tracking plot skipped: no scenario (SCN_*) frames, so no reference")
    if st is not None:
        cmds = decoded["commands"]
        tc = _bus_to_sim(st, np.asarray([t for t, _ in cmds], dtype=float)) if cmds else np.array([])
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
    if len(timing["periods_ms"]):
        written.append(plots.period_histogram(out / "command_period.png", timing["periods_ms"],
                                              limits.ECU_CYCLE_S * 1000.0))
    return [str(p) for p in written], notes


# ---------------------------------------------------------------------------------------------
# CLI

def _fmt(v, spec=".3f", unit=""):
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return f"{v:{spec}}{unit}"
    return str(v)


def format_summary(r: dict) -> str:
    lines = [f"trace {r['trace']}: {r['frames']} frames over {_fmt(r['duration_s'], '.2f', ' s')}, "
             f"bus load {_fmt(r['bus_load_pct'], '.1f', ' %')}",
             f"bad frames {r['bad_frames']}: " + (", ".join(f"{k} {v}" for k, v in r["bad_frame_kinds"].items() if v)
                                                    or "none") + f"; lost (counter gaps) {r['lost_frames']}"]
    sc = r["scenario"]
    if sc:
        lines.append(f"scenario id {sc['scenario_id']} set {sc['set_id']}: v {sc['speed_set_mps'] * 3.6:.0f} km/h, "
                     f"mu {sc['mu_nominal']:.2f}, wind {sc['wind_speed_mps'] * 3.6:.0f} km/h, C2 {sc['c2_mps2']:g}")
    else:
        lines.append("scenario: none announced in the trace (control KPIs need the SCN_* frames)")
    lines.append("")
    lines.append(f"{'message':<16}{'count':>7}{'expect':>8}{'mean ms':>9}{'std ms':>8}{'p99|d|':>8}{'maxgap':>8}"
                 f"{'load %':>8}")
    for name, m in r["messages"].items():
        if not m["count"]:
            continue
        lines.append(f"{name:<16}{m['count']:>7}{_fmt(m['expected_ms'], '.0f'):>8}{_fmt(m['period_ms_mean'], '.2f'):>9}"
                     f"{_fmt(m['jitter_ms_std'], '.2f'):>8}{_fmt(m['jitter_ms_p99'], '.2f'):>8}"
                     f"{_fmt(m['max_gap_ms'], '.1f'):>8}{_fmt(m['bus_load_pct'], '.2f'):>8}")
    tm = r["timing"]
    lines += ["", f"ECU: {r['cycles']} cycles, modes {tm['mode_counts'] or '-'}, solver {tm['solver_status_counts'] or '-'}",
              f"  command period mean {_fmt(r['period_ms_mean'])} ms, p99 |dev from 35| {_fmt(r['period_ms_p99_dev'])} ms, "
              f"max gap {_fmt(r['period_ms_max_gap'])} ms (warm-up {tm['warmup_s']:g} s discarded)",
              f"  deadline misses {_fmt(r['deadline_misses'], 'd')}, fallback cycles {_fmt(r['fallback_cycles'], 'd')}, "
              f"overruns {_fmt(tm['overruns'], 'd')}, stale inputs {_fmt(tm['stale_inputs'], 'd')}, "
              f"skipped cycles {tm['skipped_cycles']}",
              f"  state->command latency p50 {_fmt(r['latency_ms_p50'])} / p99 {_fmt(r['latency_ms_p99'])} ms; "
              f"ECU cycle_latency p99 {_fmt(r['cycle_latency_ms_p99'])} ms, input_age p99 {_fmt(r['input_age_ms_p99'])} ms",
              f"  solve time p50 {_fmt(r['solve_ms_p50'])} / p99 {_fmt(r['solve_ms_p99'])} / max {_fmt(r['solve_ms_max'])} ms"]
    lines.append("")
    if r["scenario"] and r["control"]:
        c = r["control"]
        lines += [f"control (from the trigger at t = {_fmt(c.get('t_trigger_s'), '.2f')} s, simulation time):",
                  f"  DTC {_fmt(r['dtc_m'])} m, collision {_fmt(r['collision'])}, D_off {_fmt(r['d_off_m'])} m, "
                  f"wheel locks {_fmt(r.get('wheel_lock_events'))} {c.get('wheel_lock', {}).get('events', '')}",
                  f"  M_p {_fmt(r['overshoot_pct'], '.2f')} %, T_s (2 %) {_fmt(r['settling_s'], '.2f')} s, "
                  f"T_r (10-90 %) {_fmt(r['rise_s'], '.2f')} s",
                  f"  RMS y {_fmt(r['y_rms_m'], '.4f')} m ({_fmt(r['y_nrmse_pct'], '.2f')} %), psi "
                  f"{_fmt(r['psi_rms_rad'], '.4f')} rad ({_fmt(r['psi_nrmse_pct'], '.2f')} %), r "
                  f"{_fmt(r['r_rms_radps'], '.4f')} rad/s ({_fmt(r['r_nrmse_pct'], '.2f')} %)  [% = RMS / max|ref| * 100]",
                  f"  a_y max {_fmt(r['ay_max_mps2'], '.2f')} m/s^2, beta max {_fmt(r['beta_max_deg'], '.2f')} deg, "
                  f"beta rate max {_fmt(r['beta_rate_max_degps'], '.1f')} deg/s"]
    elif r["control"]:
        lines.append(f"signals: a_y max {_fmt(r['ay_max_mps2'], '.2f')} m/s^2, beta max {_fmt(r['beta_max_deg'], '.2f')} "
                     f"deg, beta rate max {_fmt(r['beta_rate_max_degps'], '.1f')} deg/s")
    cons = (r["control"] or {}).get("constraints")
    if cons:
        over = [f"{k} (max {v['max']:.1f} > {v['limit']:.1f}, {v['samples_over']} samples)" for k, v in cons.items()
                if isinstance(v, dict) and v["samples_over"]]
        lines.append("  constraint violations: " + ("; ".join(over) if over else "none"))
    fr = r.get("friction") or {}
    if fr.get("gg"):
        lines.append(f"  g-g use ({fr['gg_source']}) max {fr['gg']['max']:.2f}, p99 {fr['gg']['p99']:.2f} of mu g")
    if fr.get("kamm"):
        lines.append("  Kamm use max " + ", ".join(f"{w} {v['max']:.2f}" for w, v in fr["kamm"].items()
                                                    if v["max"] is not None))
    for n in r["notes"]:
        lines.append(f"note: {n}")
    for p in r["plots"]:
        lines.append(f"plot: {p}")
    lines.append("KPI definitions: --json prints them under 'definitions'")
    return "\n".join(lines)


def main(args) -> int:
    try:
        result = analyze(args.trace, getattr(args, "dbc", None), getattr(args, "truth", None),
                         getattr(args, "plots", None), warmup_s=float(getattr(args, "warmup", None) or 0.0))
    except (AnalyzeError, ContractError) as exc:
        print(f"hil analyze: {exc}", file=sys.stderr)
        return 2
    if getattr(args, "json", False):
        print(json.dumps(result, indent=2))
    else:
        print(format_summary(result))
    return 0
