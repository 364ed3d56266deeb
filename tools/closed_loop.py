"""Closed loop in one process: an ECU controller against the plant model, no bus.

    tools.closed_loop.run("planar", scenario="nominal") -> dict of KPIs and solve times
    hil bench --controller planar --json

Against plant.vehicle.VehicleSim, the same model the plant process runs (tools may import
both ecu and plant; the ECU package itself may not). DTC and collision use the analyser's
geometry (tools/kpi.py). Timing: OPENBLAS_NUM_THREADS=1.
"""

from __future__ import annotations

import json as _json
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from dbc import limits  # noqa: E402
from dbc.reference import lane_change_reference  # noqa: E402
from tools import kpi  # noqa: E402


def _load_plant(scenario: str):
    from plant.params import load_vehicle_params
    from plant.scenario import load_scenario
    from plant.vehicle import VehicleSim
    sc = load_scenario(scenario)
    return VehicleSim(load_vehicle_params(), sc), sc.bus_info()


def run(controller_name: str, scenario: str = "nominal", json: bool = True,
        controller=None, record: bool = False) -> dict:
    from ecu.controller import Controller
    sim, info = _load_plant(scenario)
    ctrl = controller or Controller.load(controller_name, build_if_missing=True, progress=True)
    ctrl.warm_up()          # as the ECU does before its first cycle (ecu/runtime.py)
    n_steps = int(round(info.duration_s / limits.ECU_CYCLE_S))
    t_solve, t_feedback, iters, qp_iters, slack = [], [], [], [], []
    log = {k: [] for k in ("t", "x", "y", "psi", "vx", "delta", "delta_cmd", "tb_cmd", "tb", "ay", "vy")}
    infeasible, since_ok = 0, 0
    for k in range(n_steps):
        st = sim.measurement(k)
        res = ctrl.solve(st, info)
        t_solve.append(res.solve_time_s)
        t_feedback.append(res.feedback_time_s)
        iters.append(res.iterations)
        qp_iters.append(res.qp_iterations)
        if res.ok:
            since_ok = 0
            slack.append(res.max_slack)
        else:
            infeasible += 1
            since_ok += 1
        if ctrl.has_plan:
            angle, tb = ctrl.command(steps_ahead=1 + since_ok)
        else:
            angle, tb = st.road_wheel_angle_rad, (0.0, 0.0, 0.0, 0.0)
        sim.set_command(angle, tb)
        for key, val in (("t", st.sim_time_s), ("x", st.x_m), ("y", st.y_m), ("psi", st.yaw_rad),
                         ("vx", st.vx_mps), ("delta", st.road_wheel_angle_rad), ("delta_cmd", angle),
                         ("tb_cmd", tb), ("tb", st.brake_torque_nm), ("ay", st.ay_mps2), ("vy", st.vy_mps)):
            log[key].append(val)
        sim.advance(limits.ECU_CYCLE_S)
    x, y, psi = (np.array(log[k]) for k in ("x", "y", "psi"))
    yref, _, _ = lane_change_reference(x, np.array(log["vx"]), info.ref_amplitude_m, info.ref_slope_per_m,
                                       info.ref_inflection_x_m)
    t = np.array(log["t"])
    after = x >= info.trigger_x_m
    y_final = float(y[-1])
    # the same formulas as `hil analyze` (tools/kpi.py): step KPIs and RMS from the trigger on
    step = kpi.step_response_kpis(t[after], y[after], y_final=y_final) if after.sum() >= 2 else {}
    overshoot = step.get("overshoot_pct")
    dtc = kpi.distance_to_collision(x, y, psi, info.lead_rear_x_m, info.lead_center_y_m, info.lead_length_m,
                                    info.lead_width_m)   # the analyser's geometry (paper Fig. 5)
    collision = dtc["collision"]
    ts = np.array(t_solve) * 1e3
    out = dict(controller=controller_name, scenario=scenario, plant="plant.vehicle", solves=len(ts),
               solve_ms_p50=float(np.percentile(ts, 50)), solve_ms_p99=float(np.percentile(ts, 99)),
               solve_ms_max=float(ts.max()),
               feedback_ms_p50=float(np.percentile(np.array(t_feedback) * 1e3, 50)),
               feedback_ms_p99=float(np.percentile(np.array(t_feedback) * 1e3, 99)), iterations_max=int(max(iters)),
               qp_iterations_p50=float(np.median(qp_iters)), qp_iterations_max=int(max(qp_iters)),
               infeasible=infeasible, max_slack=float(max(slack) if slack else 0.0),
               dtc_m=dtc["dtc_m"], collision=bool(collision), overshoot_pct=overshoot,
               y_rms_m=kpi.rms(y[after] - yref[after]),
               y_final_m=y_final, ay_max_mps2=float(np.max(np.abs(log["ay"]))),
               brake_torque_max_nm=float(np.max(np.abs(np.array(log["tb_cmd"])))))
    if record:
        out["log"] = {k: np.asarray(v).tolist() for k, v in log.items()}
    return out


def main(args) -> int:
    """`hil bench --controller NAME [--scenario S] [--json]`."""
    from plant.scenario import ScenarioError
    try:
        r = run(args.controller, args.scenario)
    except ScenarioError as exc:
        print(f"hil bench: {exc}", file=sys.stderr)
        return 2
    print(_json.dumps(r) if args.json else
          "\n".join(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}" for k, v in r.items()))
    return 0
