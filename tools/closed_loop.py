"""Closed loop in one process: an ECU controller against the plant model, no bus.

    tools.closed_loop.run("planar", scenario="nominal") -> dict of KPIs and solve times

Uses plant.vehicle.VehicleSim when it exists; until then (or with plant="standin") a
small stand-in double-track with a saturating tyre, brake dead time + lag and a steering
lag, defined here and only for development. Timing: set OPENBLAS_NUM_THREADS=1.
"""

from __future__ import annotations

import json as _json
import math
import os
import sys
from dataclasses import dataclass

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from dbc import limits  # noqa: E402
from dbc.contract import ScenarioInfo, VehicleState  # noqa: E402
from dbc.reference import lane_change_reference, logistic_slope_for_c2  # noqa: E402

SV_HALF_WIDTH_M = 0.9


# --------------------------------------------------------------------------- stand-in plant
@dataclass
class StandInScenario:
    info: ScenarioInfo

    def bus_info(self) -> ScenarioInfo:
        return self.info


def standin_scenario(name: str = "nominal", speed_mps: float = 25.0, mu: float = 0.9, c2: float = 5.0,
                     prebrake_decel: float = 0.0) -> StandInScenario:
    """Paper-notes §1: trigger at a 30 m bumper gap, inflection 26 m after it."""
    trigger = 60.0
    cg_to_front = 1.05 + 0.9
    amp = 3.5
    info = ScenarioInfo(
        scenario_id=0, set_id=0 if not prebrake_decel else 5, speed_set_mps=speed_mps, mu_nominal=mu,
        wind_speed_mps=0.0, c2_mps2=c2, ref_amplitude_m=amp,
        ref_slope_per_m=logistic_slope_for_c2(c2, 25.0, amp), ref_inflection_x_m=trigger + 26.0,
        trigger_x_m=trigger, lead_rear_x_m=trigger + cg_to_front + 30.0, lead_center_y_m=0.0,
        lead_length_m=4.6, lead_width_m=1.8, prebrake_decel_mps2=prebrake_decel,
        prebrake_start_x_m=max(trigger - 2.0 * speed_mps, 0.0) if prebrake_decel else 0.0,
        duration_s=(trigger + 130.0) / speed_mps)
    return StandInScenario(info)


class StandInSim:
    """Development stand-in for plant.vehicle.VehicleSim (same calls)."""

    DT = 0.002

    def __init__(self, scenario: StandInScenario, m=1450.0, izz=2500.0, lf=1.07, lr=1.63, tf=1.53, tr=1.54,
                 h=0.55, reff=0.31, c_front=58000.0, c_rear=68000.0):
        self.sc = scenario.info
        self.m, self.izz, self.lf, self.lr, self.tf, self.tr, self.h, self.reff = m, izz, lf, lr, tf, tr, h, reff
        self.c = np.array([c_front, c_front, c_rear, c_rear])
        self.t = 0.0
        v = self.sc.speed_set_mps
        self.s = dict(vx=v, vy=0.0, r=0.0, psi=0.0, x=0.0, y=0.0, delta=0.0)
        self.tb = np.zeros(4)
        self.delta_cmd = 0.0
        self.tb_cmd = np.zeros(4)
        self._hist = []  # (time, tb_cmd) for the dead time
        self.ax = self.ay = 0.0

    def set_command(self, angle_rad, torques):
        self.delta_cmd = float(angle_rad)
        self.tb_cmd = np.clip(np.asarray(torques, float), 0, limits.BRAKE_TORQUE_MAX_NM)
        self._hist.append((self.t, self.tb_cmd.copy()))

    def _delayed_cmd(self):
        out = np.zeros(4)
        for j, td in enumerate((0.06, 0.06, 0.02, 0.02)):
            for t, c in reversed(self._hist):
                if t <= self.t - td:
                    out[j] = c[j]
                    break
        return out

    def _forces(self, vx, vy, r, delta, tb):
        g = limits.GRAVITY_MPS2
        mu = self.sc.mu_nominal
        L = self.lf + self.lr
        fz0 = np.array([self.m * g * self.lr / (2 * L)] * 2 + [self.m * g * self.lf / (2 * L)] * 2)
        dfx = self.m * self.ax * self.h / (2 * L)
        dfy = self.m * self.ay * self.h / (0.5 * (self.tf + self.tr)) * np.array([0.55, 0.45])
        fz = np.maximum(fz0 + np.array([-dfx - dfy[0], -dfx + dfy[0], dfx - dfy[1], dfx + dfy[1]]), 50.0)
        a = np.array([delta - math.atan2(vy + self.lf * r, vx - 0.5 * self.tf * r),
                      delta - math.atan2(vy + self.lf * r, vx + 0.5 * self.tf * r),
                      -math.atan2(vy - self.lr * r, vx - 0.5 * self.tr * r),
                      -math.atan2(vy - self.lr * r, vx + 0.5 * self.tr * r)])
        C = 1.3
        B = self.c / (C * mu * fz)
        fx = -tb / self.reff
        fx = np.clip(fx, -mu * fz, mu * fz)
        fy_max = np.sqrt(np.maximum((mu * fz) ** 2 - fx ** 2, 0.0))
        fy = fy_max * np.sin(C * np.arctan(B * a))
        return fx, fy

    def _deriv(self, s, tb):
        vx, vy, r, psi, delta = s["vx"], s["vy"], s["r"], s["psi"], s["delta"]
        fx, fy = self._forces(vx, vy, r, delta, tb)
        c, sn = math.cos(delta), math.sin(delta)
        fxf, fyf = fx[0] + fx[1], fy[0] + fy[1]
        drag = 0.5 * 1.2 * 0.65 * vx * vx
        ax_b = (fxf * c - fyf * sn + fx[2] + fx[3] - drag) / self.m
        ay_b = (fxf * sn + fyf * c + fy[2] + fy[3]) / self.m
        rdot = (self.lf * (fxf * sn + fyf * c) - self.lr * (fy[2] + fy[3])
                + 0.5 * self.tf * (fx[1] - fx[0]) * c + 0.5 * self.tf * (fy[0] - fy[1]) * sn
                + 0.5 * self.tr * (fx[3] - fx[2])) / self.izz
        return dict(vx=ax_b + vy * r, vy=ay_b - vx * r, r=rdot, psi=r,
                    x=vx * math.cos(psi) - vy * math.sin(psi), y=vx * math.sin(psi) + vy * math.cos(psi),
                    delta=float(np.clip((self.delta_cmd - delta) / 0.04, -limits.ROAD_WHEEL_RATE_MAX_RADPS,
                                        limits.ROAD_WHEEL_RATE_MAX_RADPS))), ax_b, ay_b, drag

    def advance(self, dt):
        n = max(1, int(round(dt / self.DT)))
        h = dt / n
        for _ in range(n):
            tcmd = self._delayed_cmd()
            lag = np.array([0.12, 0.12, 0.05, 0.05])
            self.tb += h * (tcmd - self.tb) / lag
            d1, ax, ay, drag = self._deriv(self.s, self.tb)
            mid = {k: self.s[k] + 0.5 * h * d1[k] for k in self.s}
            d2, ax, ay, drag = self._deriv(mid, self.tb)
            self.s = {k: self.s[k] + h * d2[k] for k in self.s}
            self.ax, self.ay = ax, ay
            self.drive = drag * self.reff if self.sc.prebrake_decel_mps2 == 0 else 0.0
            self.t += h

    def measurement(self, k) -> VehicleState:
        s = self.s
        return VehicleState(plant_step=int(k), sim_time_s=self.t, vx_mps=s["vx"], vy_mps=s["vy"],
                            yaw_rate_radps=s["r"], yaw_rad=s["psi"], x_m=s["x"], y_m=s["y"],
                            road_wheel_angle_rad=s["delta"], brake_torque_nm=tuple(self.tb),
                            wheel_speed_radps=(s["vx"] / self.reff,) * 4, ax_mps2=self.ax, ay_mps2=self.ay,
                            drive_torque_nm=getattr(self, "drive", 0.0))


# --------------------------------------------------------------------------- KPIs
def dtc_and_collision(xs, ys, psis, info: ScenarioInfo, cg_to_front_m: float):
    """DTC [m]: lateral gap between the lead's left-rear corner and the SV's right-front
    corner when that corner reaches the lead's rear (paper Fig. 5); collision if any SV
    corner enters the lead's rectangle."""
    xs, ys, psis = map(np.asarray, (xs, ys, psis))
    c, s = np.cos(psis), np.sin(psis)
    rf_x = xs + c * cg_to_front_m + s * SV_HALF_WIDTH_M
    rf_y = ys + s * cg_to_front_m - c * SV_HALF_WIDTH_M
    lead_left = info.lead_center_y_m + 0.5 * info.lead_width_m
    lead_right = info.lead_center_y_m - 0.5 * info.lead_width_m
    x0, x1 = info.lead_rear_x_m, info.lead_rear_x_m + info.lead_length_m
    i = np.nonzero(rf_x >= x0)[0]
    if i.size == 0:
        dtc = float("nan")
    elif i[0] == 0:
        dtc = float(rf_y[0] - lead_left)
    else:
        k = i[0]
        a = (x0 - rf_x[k - 1]) / (rf_x[k] - rf_x[k - 1])
        dtc = float(rf_y[k - 1] + a * (rf_y[k] - rf_y[k - 1]) - lead_left)
    collision = False
    cg_to_rear = 4.6 - cg_to_front_m
    for lx, ly in ((cg_to_front_m, -SV_HALF_WIDTH_M), (cg_to_front_m, SV_HALF_WIDTH_M),
                   (-cg_to_rear, -SV_HALF_WIDTH_M), (-cg_to_rear, SV_HALF_WIDTH_M)):
        px = xs + c * lx - s * ly
        py = ys + s * lx + c * ly
        inside = (px >= x0) & (px <= x1) & (py <= lead_left) & (py >= lead_right)
        collision |= bool(np.any(inside))
    return max(dtc, 0.0) if not collision else 0.0, collision or dtc <= 0.0


def _load_plant(scenario: str, plant: str):
    if plant in ("auto", "real"):
        try:
            from plant.params import load_vehicle_params
            from plant.scenario import load_scenario
            from plant.vehicle import VehicleSim
            sc = load_scenario(scenario)
            return VehicleSim(load_vehicle_params(), sc), sc.bus_info(), "plant.vehicle"
        except ImportError:
            if plant == "real":
                raise
    sc = standin_scenario(scenario)
    return StandInSim(sc), sc.bus_info(), "standin"


def run(controller_name: str, scenario: str = "nominal", json: bool = True, plant: str = "auto",
        controller=None, record: bool = False) -> dict:
    from ecu.controller import Controller
    sim, info, plant_kind = _load_plant(scenario, plant)
    ctrl = controller or Controller.load(controller_name, build_if_missing=True, progress=True)
    ctrl.warm_up()          # as the ECU does before its first cycle (ecu/runtime.py)
    n_steps = int(round(info.duration_s / limits.ECU_CYCLE_S))
    t_solve, iters, qp_iters, slack = [], [], [], []
    log = {k: [] for k in ("t", "x", "y", "psi", "vx", "delta", "delta_cmd", "tb_cmd", "tb", "ay", "vy")}
    infeasible, since_ok = 0, 0
    for k in range(n_steps):
        st = sim.measurement(k)
        res = ctrl.solve(st, info)
        t_solve.append(res.solve_time_s)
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
    after = x >= info.trigger_x_m
    y_final = float(y[-1])
    overshoot = 100.0 * (float(np.max(y[after])) - y_final) / y_final if after.any() and y_final > 0 else float("nan")
    veh = ctrl.vehicle
    dtc, collision = dtc_and_collision(x, y, psi, info, veh.lf_m + veh.front_overhang_m)
    ts = np.array(t_solve) * 1e3
    out = dict(controller=controller_name, scenario=scenario, plant=plant_kind, solves=len(ts),
               solve_ms_p50=float(np.percentile(ts, 50)), solve_ms_p99=float(np.percentile(ts, 99)),
               solve_ms_max=float(ts.max()), iterations_max=int(max(iters)),
               qp_iterations_p50=float(np.median(qp_iters)), qp_iterations_max=int(max(qp_iters)),
               infeasible=infeasible, max_slack=float(max(slack) if slack else 0.0),
               dtc_m=dtc, collision=bool(collision), overshoot_pct=overshoot,
               y_rms_m=float(np.sqrt(np.mean((y[after] - yref[after]) ** 2))) if after.any() else float("nan"),
               y_final_m=y_final, ay_max_mps2=float(np.max(np.abs(log["ay"]))),
               brake_torque_max_nm=float(np.max(np.abs(np.array(log["tb_cmd"])))))
    if record:
        out["log"] = {k: np.asarray(v).tolist() for k, v in log.items()}
    return out


def main(argv=None):
    import argparse
    ap = argparse.ArgumentParser(description="closed loop: ECU controller against the plant model")
    ap.add_argument("--controller", default="planar")
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--plant", default="auto", choices=("auto", "real", "standin"))
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    r = run(a.controller, a.scenario, json=a.json, plant=a.plant)
    print(_json.dumps(r, indent=1) if a.json else
          " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()))


if __name__ == "__main__":
    sys.exit(main())
