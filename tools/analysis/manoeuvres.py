"""Per-manoeuvre KPIs of a track (plant/track.py): the samples split at each re-base (a change
of VEH_TIME.frame_seq), each piece analysed against the scenario announced for its frame, as a
single lane change is: DTC against its lead and overshoot of the lateral step from its trigger.
A right lane change is mirrored (y, yaw and the lead's y negated), so the DTC geometry (the SV's
right-front corner against the lead's left-rear one) is the same either way."""

import numpy as np

from tools import kpi
from tools.analysis.timing import stat

ANNOUNCE_LOOKBACK_S = 0.5      # bus s: a frame's announcement goes out just before its first sample


def segments(st) -> list:
    """(start, stop) index ranges of the samples of one local frame each, in order."""
    f = st["frame_seq"]
    cuts = np.flatnonzero(np.diff(f) != 0) + 1
    bounds = np.concatenate([[0], cuts, [f.size]])
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def is_track(st) -> bool:
    return st is not None and len(segments(st)) > 1


def _info_for(decoded, frame_seq: int, t0_bus: float, t1_bus: float):
    """The announcement for this frame around its samples (frame_seq repeats every 16 frames:
    time picks the right one)."""
    for t, info in decoded.scenarios:
        if info.frame_seq == frame_seq and t0_bus - ANNOUNCE_LOOKBACK_S <= t <= t1_bus:
            return info
    return None


def manoeuvre(st, a: int, b: int, info, index: int, last: bool) -> dict:
    t, x, y, yaw = st["t"][a:b], st["x_m"][a:b], st["y_m"][a:b], st["yaw_rad"][a:b]
    sign = 1.0 if info.ref_amplitude_m >= 0 else -1.0
    dtc = kpi.distance_to_collision(x, sign * y, sign * yaw, info.lead_rear_x_m, sign * info.lead_center_y_m,
                                    info.lead_length_m, info.lead_width_m)
    after = np.flatnonzero(x >= info.trigger_x_m)
    step = {}
    if after.size >= 2:
        k0 = int(after[0])
        step = kpi.step_response_kpis(t[k0:], y[k0:], y_final=float(y[-1]))
    complete = bool(dtc["passed"] or dtc["collision"])
    return {"index": index, "t_start_s": float(t[0]), "t_end_s": float(t[-1]), "frame_seq": int(info.frame_seq),
            "direction": "left" if sign > 0 else "right", "speed_kph": info.speed_set_mps * 3.6,
            "mu": info.mu_nominal, "complete": complete and (not last or after.size > 0),
            "dtc_m": dtc["dtc_m"], "collision": bool(dtc["collision"]), "overshoot_pct": step.get("overshoot_pct"),
            "settling_s": step.get("settling_s"), "y_final_m": float(y[-1])}


def track_kpis(decoded, st) -> dict:
    """Every manoeuvre of a track trace and the distribution of DTC and overshoot over them."""
    rows, notes = [], []
    segs = segments(st)
    for i, (a, b) in enumerate(segs):
        info = _info_for(decoded, int(st["frame_seq"][a]), float(st["t_bus"][a]), float(st["t_bus"][b - 1]))
        if info is None:
            notes.append(f"manoeuvre {i}: no announcement of frame {int(st['frame_seq'][a])} near its samples; left out")
            continue
        rows.append(manoeuvre(st, a, b, info, i, last=i == len(segs) - 1))
    done = [r for r in rows if r["complete"]]
    dtc = [r["dtc_m"] for r in done if r["dtc_m"] is not None]
    over = [r["overshoot_pct"] for r in done if r["overshoot_pct"] is not None]
    return {"manoeuvres": len(done), "segments": len(segs), "collisions": sum(r["collision"] for r in done),
            "dtc_m": {**stat(dtc), "min": float(min(dtc)) if dtc else None},
            "overshoot_pct": stat(over), "by_direction": {d: sum(r["direction"] == d for r in done) for d in ("left", "right")},
            "list": rows, "notes": notes}
