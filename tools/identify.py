"""`hil identify`: identify the ECU's vehicle model from the plant, as on a proving ground.

The plant stands in for the car: its own simulation (plant.vehicle, real-time free) is driven
open loop through the standard test manoeuvres, and only what a test engineer measures is used
(road-wheel angle, speed, yaw rate, lateral/longitudinal acceleration, wheel speeds, brake
torque sensors), never the plant's parameter file. Mass, CG position (axle scales) and tracks
are measured statically and stay as in the calibration.

Manoeuvres (ISO 7401 step steer / frequency response, ISO 4138 slow ramp steer, straight braking):
  - step steer 0.5 deg road-wheel angle (a_y ~ 1 m/s^2: linear range) at each speed;
  - sine sweep 0.2-3 Hz, 0.3 deg, at each speed;
  - ramp steer 0.6 deg/s to the limit at 90 km/h on mu 0.5 / 0.7 / 0.9: usable lateral friction
    (the calibration's value); at 60 and 120 km/h on mu 0.9 for its speed dependence (reported);
  - straight braking: a light step (brake lags, longitudinal slip stiffness) and a slow ramp to
    the limit on mu 0.5 / 0.7 / 0.9: usable longitudinal friction.

Fits (scipy least_squares, 1-sigma errors from the Jacobian and the residual variance):
  - axle cornering stiffnesses C_f, C_r of the linear bicycle (the planar model's small-signal
    behaviour) jointly over step + sweep at all speeds, on yaw rate and lateral acceleration.
    I_zz stays the measured one (a yaw-inertia rig): fitted freely it comes out ~14 % low,
    absorbing the tyre relaxation lag the ECU's model does not have (reported as a diagnostic);
  - brake lag per axle: first-order lag plus dead time on the torque sensor's step response;
  - C_kappa: F_x / kappa of the front tyres in the light braking step;
  - usable friction: peak a_y (ramp steer) and peak deceleration (braking ramp) over mu g.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lsim
from tqdm import tqdm

from dbc.limits import GRAVITY_MPS2

SPEEDS_KPH = (60.0, 90.0, 120.0)
FRICTION_MUS = (0.5, 0.7, 0.9)
STEP_RAD = math.radians(0.5)
SWEEP_RAD = math.radians(0.3)
SWEEP_HZ = (0.2, 2.0)     # a lane change is ~0.3-0.8 Hz; above ~2 Hz the tyre lag the model lacks dominates
SWEEP_S = 15.0
RAMP_RADPS = math.radians(0.6)
RAMP_SPEED_KPH = 90.0
SAMPLE_S = 0.005          # logging rate of the "measurement system": 200 Hz


def _sim(params, speed_mps: float, mu: float, abs_enabled: bool = False):
    from plant.scenario import load_scenario
    from plant.vehicle import VehicleSim
    sc = dataclasses.replace(load_scenario("nominal"), speed_set_mps=speed_mps, mu=mu, wind_speed_mps=0.0)
    return VehicleSim(params, sc, abs_enabled=abs_enabled)


def run_manoeuvre(sim, duration_s: float, steer=None, brake=None, stop=None) -> dict:
    """Drive `sim` open loop: steer(t) [rad], brake(t) -> 4 torques; log the measured channels."""
    n_log = max(1, int(round(SAMPLE_S / sim.dt_s)))
    cols = {k: [] for k in ("t", "vx", "vy", "r", "ax", "ay", "delta", "w_fl", "w_fr", "w_rl", "w_rr",
                            "tb_fl", "tb_rl", "cmd_fl", "cmd_rl")}
    zero = (0.0, 0.0, 0.0, 0.0)
    for k in range(int(round(duration_s / sim.dt_s))):
        t = sim.time_s
        cmd = brake(t) if brake else zero
        sim.set_command(steer(t) if steer else 0.0, cmd)
        sim.step()
        if k % n_log == 0:
            w = sim.wheel_speed_radps
            for key, v in (("t", sim.time_s), ("vx", sim.vx_mps), ("vy", sim.vy_mps), ("r", sim.yaw_rate_radps),
                           ("ax", sim.ax_mps2), ("ay", sim.ay_mps2), ("delta", sim.road_wheel_angle_rad),
                           ("w_fl", w[0]), ("w_fr", w[1]), ("w_rl", w[2]), ("w_rr", w[3]),
                           ("tb_fl", sim.brake_torque_nm[0]), ("tb_rl", sim.brake_torque_nm[2]),
                           ("cmd_fl", cmd[0]), ("cmd_rl", cmd[2])):
                cols[key].append(v)
        if stop is not None and stop(sim):
            break
    return {k: np.asarray(v) for k, v in cols.items()}


def collect(params, mu_linear: float = 0.9, progress: bool = True) -> dict:
    """Run every manoeuvre once; returns {name: log}."""
    jobs = []
    for kph in SPEEDS_KPH:
        v = kph / 3.6
        jobs.append((f"step_{kph:.0f}", v, mu_linear, 5.0, lambda t: STEP_RAD if t >= 1.0 else 0.0, None, None))
        f0, f1 = SWEEP_HZ
        rate = (f1 - f0) / SWEEP_S

        def sweep(t, f0=f0, rate=rate):
            tau = t - 1.0
            return SWEEP_RAD * math.sin(2 * math.pi * (f0 * tau + 0.5 * rate * tau * tau)) if 0.0 <= tau <= SWEEP_S else 0.0
        jobs.append((f"sweep_{kph:.0f}", v, mu_linear, SWEEP_S + 2.0, sweep, None, None))
    for kph in SPEEDS_KPH:                         # the speed dependence, at the highest mu
        if kph != RAMP_SPEED_KPH:
            jobs.append((f"ramp_v{kph:.0f}_mu{FRICTION_MUS[-1]:.1f}", kph / 3.6, FRICTION_MUS[-1], 22.0,
                         lambda t: RAMP_RADPS * max(0.0, t - 1.0), None, None))
    for mu in FRICTION_MUS:
        v = RAMP_SPEED_KPH / 3.6
        jobs.append((f"ramp_mu{mu:.1f}", v, mu, 22.0, lambda t: RAMP_RADPS * max(0.0, t - 1.0), None, None))
        # braking ramp, front:rear 3:1 (about the ideal distribution), slow enough to be quasi-static
        jobs.append((f"brake_ramp_mu{mu:.1f}", v, mu, 6.0, None,
                     lambda t: (1500.0 * max(0.0, t - 0.5),) * 2 + (500.0 * max(0.0, t - 0.5),) * 2,
                     lambda s: s.vx_mps < 5.0))
    v = RAMP_SPEED_KPH / 3.6
    jobs.append(("brake_step", v, mu_linear, 2.0, None,
                 lambda t: (300.0, 300.0, 100.0, 100.0) if t >= 0.5 else (0.0,) * 4, None))
    out = {}
    for name, v, mu, dur, steer, brake, stop in tqdm(jobs, desc="identify: manoeuvres", unit="run", disable=not progress):
        log = run_manoeuvre(_sim(params, v, mu), dur, steer, brake, stop)
        log["mu"] = mu
        out[name] = log
    return out


# --------------------------------------------------------------------------------------------
# fits

def bicycle_response(theta, log, veh) -> tuple[np.ndarray, np.ndarray]:
    """Linear bicycle (axle stiffness C_f, C_r [N/rad], I_zz) driven by the measured road-wheel
    angle at the log's mean speed: (yaw rate, lateral acceleration)."""
    cf, cr, izz = theta
    m, lf, lr = veh.mass_kg, veh.lf_m, veh.lr_m
    v = float(np.mean(log["vx"]))
    a = np.array([[-(cf + cr) / (m * v), (lr * cr - lf * cf) / (m * v) - v],
                  [(lr * cr - lf * cf) / (izz * v), -(lf * lf * cf + lr * lr * cr) / (izz * v)]])
    b = np.array([[cf / m], [lf * cf / izz]])
    c = np.array([[0.0, 1.0], [a[0, 0], a[0, 1] + v]])
    d = np.array([[0.0], [b[0, 0]]])
    _, y, _ = lsim((a, b, c, d), log["delta"], log["t"] - log["t"][0])
    return y[:, 0], y[:, 1]


def fit_bicycle(logs: dict, veh, names, fit_izz: bool = False) -> dict:
    """Joint least-squares fit of C_f, C_r (and I_zz if fit_izz; else the measured one stays);
    residuals scaled by each channel's RMS."""
    scale = np.array([1e5, 1e5, 1e3])[: 3 if fit_izz else 2]
    izz_fixed = veh.yaw_inertia_kgm2

    def full(z):
        th = z * scale
        return th if fit_izz else np.array([th[0], th[1], izz_fixed])

    def residuals(z):
        theta = full(z)
        res = []
        for n in names:
            r_m, ay_m = bicycle_response(theta, logs[n], veh)
            r_s = np.sqrt(np.mean(logs[n]["r"] ** 2)) + 1e-9
            a_s = np.sqrt(np.mean(logs[n]["ay"] ** 2)) + 1e-9
            res += [(r_m - logs[n]["r"]) / r_s, (ay_m - logs[n]["ay"]) / a_s]
        return np.concatenate(res)

    z0 = np.array([2.0 * veh.c_alpha_front_npr, 2.0 * veh.c_alpha_rear_npr, veh.yaw_inertia_kgm2])[: scale.size] / scale
    sol = least_squares(residuals, z0, x_scale="jac")
    dof = max(1, sol.fun.size - sol.x.size)
    s2 = float(sol.fun @ sol.fun) / dof
    cov = np.linalg.pinv(sol.jac.T @ sol.jac) * s2
    theta = full(sol.x)
    sigma = np.concatenate([np.sqrt(np.diag(cov)) * scale, [] if fit_izz else [0.0]])
    per = {}
    for n in names:
        r_m, ay_m = bicycle_response(theta, logs[n], veh)
        per[n] = {"r_rms_err_pct": float(np.sqrt(np.mean((r_m - logs[n]["r"]) ** 2)) / np.sqrt(np.mean(logs[n]["r"] ** 2)) * 100),
                  "ay_rms_err_pct": float(np.sqrt(np.mean((ay_m - logs[n]["ay"]) ** 2)) / np.sqrt(np.mean(logs[n]["ay"] ** 2)) * 100)}
    return {"cf_axle_npr": float(theta[0]), "cr_axle_npr": float(theta[1]), "izz_kgm2": float(theta[2]),
            "cf_sigma": float(sigma[0]), "cr_sigma": float(sigma[1]), "izz_sigma": float(sigma[2]),
            "izz_fitted": bool(fit_izz), "residual_rms": float(math.sqrt(s2)), "per_run": per}


def yaw_gain(log, t_from: float = 3.5) -> float:
    """Steady-state yaw-rate gain r / delta [1/s] of a step-steer log (mean over t >= t_from)."""
    m = log["t"] >= t_from
    return float(np.mean(log["r"][m]) / np.mean(log["delta"][m]))


def model_yaw_gain(cf, cr, veh, v) -> float:
    """Linear bicycle r / delta = v / (L + K v^2), K = m (lr C_r - lf C_f) / (L C_f C_r) [s^2/m]."""
    L = veh.lf_m + veh.lr_m
    k = veh.mass_kg * (veh.lr_m * cr - veh.lf_m * cf) / (L * cf * cr)
    return v / (L + k * v * v)


def fit_brake_lag(log, torque: str, cmd: str) -> dict:
    """Dead time T_d and lag T_l of the torque sensor's step response (first order plus dead time)."""
    t, y, u = log["t"], log[torque], log[cmd]
    t0 = float(t[np.flatnonzero(u > 0)[0]])
    y_ss = float(u.max())

    def model(z):
        td, tl = z
        tau = np.maximum(t - t0 - td, 0.0)
        return y_ss * (1.0 - np.exp(-tau / tl))
    sol = least_squares(lambda z: model(z) - y, np.array([0.03, 0.08]), bounds=([0.0, 1e-3], [0.5, 1.0]))
    dof = max(1, y.size - 2)
    s2 = float(sol.fun @ sol.fun) / dof
    sig = np.sqrt(np.diag(np.linalg.pinv(sol.jac.T @ sol.jac) * s2))
    return {"dead_time_s": float(sol.x[0]), "lag_s": float(sol.x[1]), "dead_time_sigma": float(sig[0]),
            "lag_sigma": float(sig[1]), "rms_nm": float(math.sqrt(s2))}


def fit_slip_stiffness(log, veh, t_from: float = 1.3) -> dict:
    """C_kappa [N] per front tyre: brake force T_b / r over the measured slip 1 - omega r / v_x."""
    m = log["t"] >= t_from
    kappa = 1.0 - log["w_fl"][m] * veh.wheel_radius_m / log["vx"][m]
    fx = log["tb_fl"][m] / veh.wheel_radius_m
    c = float(np.sum(fx * kappa) / np.sum(kappa * kappa))
    res = fx - c * kappa
    sig = float(np.sqrt(np.sum(res ** 2) / max(1, res.size - 1) / np.sum(kappa * kappa)))
    return {"c_kappa_n": c, "c_kappa_sigma": sig, "kappa_mean": float(np.mean(kappa))}


def usable_friction(logs: dict) -> dict:
    """Peak |a_y| in the ramp steers and peak deceleration in the braking ramps, over mu g
    (0.1 s moving average: the peak of a quasi-static manoeuvre, not a spike)."""
    out = {"lateral": {}, "longitudinal": {}, "lateral_by_speed": {}}
    k = max(1, int(round(0.1 / SAMPLE_S)))
    box = np.ones(k) / k
    for name, log in logs.items():
        mu_g = log["mu"] * GRAVITY_MPS2
        if name.startswith("ramp_"):
            val = float(np.max(np.abs(np.convolve(log["ay"], box, "valid")))) / mu_g
            kph = round(float(log["vx"][0]) * 3.6)
            if name.startswith("ramp_mu"):               # the calibration's: 90 km/h, every mu
                out["lateral"][log["mu"]] = val
            if log["mu"] == FRICTION_MUS[-1]:
                out["lateral_by_speed"][kph] = val
        elif name.startswith("brake_ramp_"):
            out["longitudinal"][log["mu"]] = float(np.max(-np.convolve(log["ax"], box, "valid"))) / mu_g
    return out


def identify(params=None, progress: bool = True) -> dict:
    """Run the manoeuvres and every fit; returns the logs and a JSON-ready result."""
    from ecu.calibration import load_vehicle
    from plant.params import load_vehicle_params
    params = params or load_vehicle_params()
    veh = load_vehicle()
    logs = collect(params, progress=progress)
    lin = [n for n in logs if n.startswith(("step_", "sweep_"))]
    bic = fit_bicycle(logs, veh, lin)
    bic_free = fit_bicycle(logs, veh, lin, fit_izz=True)      # diagnostic: what a free I_zz would absorb
    gains = []
    for kph in SPEEDS_KPH:
        log = logs[f"step_{kph:.0f}"]
        g_plant = yaw_gain(log)
        g_fit = model_yaw_gain(bic["cf_axle_npr"], bic["cr_axle_npr"], veh, float(np.mean(log["vx"])))
        g_old = model_yaw_gain(2 * veh.c_alpha_front_npr, 2 * veh.c_alpha_rear_npr, veh, float(np.mean(log["vx"])))
        gains.append({"speed_kph": kph, "plant": g_plant, "identified": g_fit, "calibration_before": g_old,
                      "identified_err_pct": (g_fit / g_plant - 1) * 100, "before_err_pct": (g_old / g_plant - 1) * 100})
    fric = usable_friction(logs)
    result = {
        "bicycle": bic, "bicycle_free_izz": {k: v for k, v in bic_free.items() if k != "per_run"}, "yaw_gain": gains,
        "brake_front": fit_brake_lag(logs["brake_step"], "tb_fl", "cmd_fl"),
        "brake_rear": fit_brake_lag(logs["brake_step"], "tb_rl", "cmd_rl"),
        "slip_stiffness": fit_slip_stiffness(logs["brake_step"], veh),
        "friction": fric,
        "friction_usable_lateral": float(min(fric["lateral"].values())),
        "friction_usable_longitudinal": float(min(fric["longitudinal"].values())),
    }
    return {"logs": logs, "result": result}


def main(args) -> int:
    from pathlib import Path

    from tools.identify_report import install_calibration, write_report
    out = Path(args.output)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"hil identify: cannot create {out}: {exc.strerror or exc}; pick a writable -o DIR")
        return 2
    res = identify(progress=True)
    cal_path = write_report(res, out)
    if args.install:
        print(f"installed as the ECU's default calibration: {install_calibration(cal_path)}")
    print(f"report {out / 'identify.md'}, calibration {cal_path}")
    return 0


__all__ = ["identify", "collect", "fit_bicycle", "fit_brake_lag", "fit_slip_stiffness", "usable_friction",
           "model_yaw_gain", "yaw_gain", "bicycle_response", "main"]
