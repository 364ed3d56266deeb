"""Control KPIs of a decoded trace against the announced scenario: step response of the lane
change, tracking errors against the rebuilt reference, DTC, side slip, constraint checks, and
the friction use (g-g from the bus or the truth, Kamm circles from the truth). Simulation time
(plant_step * plant_dt) is the time base (docs: KPI conventions)."""

import math

import numpy as np

from dbc import limits
from dbc.reference import lane_change_reference
from tools import kpi
from tools.analysis.decoding import bus_to_sim
from tools.analysis.reading import truth_wheels

CONTROL_KEYS = ("dtc_m", "collision", "overshoot_pct", "settling_s", "rise_s", "y_rms_m", "y_nrmse_pct", "psi_rms_rad",
                "psi_nrmse_pct", "r_rms_radps", "r_nrmse_pct", "d_off_m", "ay_max_mps2", "beta_max_deg",
                "beta_rate_max_degps", "overshoot_vs_ref_pct", "brake_after_settling_nm", "brake_cmd_after_settling_nm",
                "brake_differential_end_nm")


def constraint_checks(st, decoded, beta, beta_rate) -> dict:
    swa_act = np.abs(st["road_wheel_angle_rad"]) * limits.STEERING_RATIO
    cmds = [c for _, c in decoded.commands]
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


def brake_after_settling(decoded, st, t_settled, truth=None) -> dict:
    """Brake torque, actual and commanded (ECU_BRAKE_CMD, its bus time mapped to simulation time),
    from the settling instant of the lane change on (docs/kpis.md §2.1). The actual torque comes
    from the truth CSV when it has the wheels' torques (every plant step: a decaying torque's peak
    falls between the bus samples, 35 ms apart in lockstep), else from the VEH_* samples."""
    cmds = decoded.commands
    t_cmd = bus_to_sim(st, np.array([t for t, _ in cmds], dtype=float)) if cmds else np.zeros(0)
    tb_cmd = np.array([c.brake_torque_cmd_nm for _, c in cmds], dtype=float).reshape(-1, 4)
    cols = [truth.get(f"brake_torque_{w}_nm") for w in limits.WHEELS] if truth else [None]
    if truth and truth.get("time_s") is not None and all(c is not None for c in cols):
        source, t_act, tb_act = "truth", truth["time_s"], np.stack(cols, axis=1)   # plant.vehicle.TRUTH_COLUMNS
    else:
        source, t_act, tb_act = "bus", st["t"], st["brake_torque_nm"]
    out = {"t_settled_s": t_settled, "actual_source": source, "actual": kpi.brake_after(t_act, tb_act, t_settled),
           "bus": kpi.brake_after(st["t"], st["brake_torque_nm"], t_settled),
           "command": kpi.brake_after(t_cmd, tb_cmd, t_settled)}
    for side in ("actual", "bus", "command"):
        j = out[side]["peak_wheel"]
        out[side]["peak_wheel"] = None if j is None else limits.WHEELS[j]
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
    # the settling instant: the trigger sample (where the step window and T_s start) + T_s
    t_settled = float(tw[0]) + step["settling_s"] if step.get("settling_s") is not None else None
    brakes = brake_after_settling(decoded, st, t_settled, truth)
    if t_settled is None:
        notes.append("the lane change never settled within the trace (2 % band): no brake-after-settling KPI")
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
        "brake_after_settling_nm": brakes["actual"]["peak_nm"], "brake_cmd_after_settling_nm": brakes["command"]["peak_nm"],
        "brake_differential_end_nm": brakes["actual"]["differential_end_nm"], "brake_after_settling": brakes,
        "constraints": constraint_checks(st, decoded, beta, beta_rate),
        "wheel_lock": kpi.wheel_lock(t, vx, st["wheel_speed_radps"]),
        "notes": notes,
        "_series": {"y_ref": y_ref, "psi_ref": psi_ref, "r_ref": r_ref, "beta": beta,
                    # the DTC instant for the path plot: the pass, or the first contact of a collision
                    "dtc_index": dtc.get("first_collision_index") if dtc["collision"] else dtc.get("pass_index")},
    }
    # what the ECU says it tracked, against the rebuilt reference at the latest state before it
    if decoded.ecu_ref:
        tb = np.asarray([t for t, _ in decoded.ecu_ref])
        order = np.argsort(st["t_bus"])
        idx = np.searchsorted(st["t_bus"][order], tb, side="right") - 1
        ok = idx >= 0
        if ok.any():
            yr_ecu = np.asarray([v["y_ref"] for _, v in decoded.ecu_ref])[ok]
            out["ecu_ref_y_dev_max_m"] = float(np.max(np.abs(yr_ecu - y_ref[order][idx[ok]])))
    return out


def friction_use(st, info, truth) -> dict:
    mu = info.mu_nominal if info is not None else 1.0
    out = {"gg": None, "kamm": None, "gg_source": None}
    ax = ay = None
    if truth:
        ax, ay = truth.get("ax_mps2"), truth.get("ay_mps2")   # the plant's names (plant.vehicle.TRUTH_COLUMNS)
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
