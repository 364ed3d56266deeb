"""Dugoff-scaled cornering stiffness from measured signals (paper-notes §2.5, B.15-B.25).

The prediction models use F_y = C_alpha^non * alpha with C_alpha^non = C_alpha f(lambda)/(1-kappa)
held constant over the horizon: it needs the wheel speeds (slip ratio kappa), which are
measured but not prediction states, so it is evaluated here each cycle and passed to the
solver as online data. numpy only (runtime).
"""

from __future__ import annotations

import math

import numpy as np

from dbc import limits
from ecu.calibration import Vehicle

KAPPA_MAX = 0.95     # keeps 1/(1-kappa) finite on a locked wheel
FZ_MIN_FRACTION = 0.05  # a lifted wheel keeps a sliver of load (and of stiffness)


def wheel_loads(veh: Vehicle, ax: float, ay: float, transfer: bool = True) -> np.ndarray:
    """(22)-(23) quasi-static loads (fl, fr, rl, rr) [N] from measured accelerations."""
    g = limits.GRAVITY_MPS2
    fz0 = np.array(veh.static_wheel_loads_n(g))
    if not transfer:
        return fz0
    gf, gr = veh.lateral_transfer_gains(g)
    m = veh.mass_kg
    fzx = m * ax * veh.cg_height_m / (2.0 * veh.wheelbase_m)
    fz = fz0 + np.array([-fzx - m * ay * gf, -fzx + m * ay * gf, fzx - m * ay * gr, fzx + m * ay * gr])
    return np.maximum(fz, FZ_MIN_FRACTION * fz0)


def slip_angles(veh: Vehicle, vx, vy, r, delta, bicycle: bool = False) -> np.ndarray:
    lf, lr, tf, tr = veh.lf_m, veh.lr_m, veh.track_front_m, veh.track_rear_m
    if bicycle:
        af = delta - math.atan2(vy + lf * r, vx)
        ar = -math.atan2(vy - lr * r, vx)
        return np.array([af, af, ar, ar])
    # (B.21)-(B.24); the front wheel frame rotated by delta
    vf_lat = vy + lf * r
    out = []
    for sgn in (-1.0, 1.0):
        vlong = vx + sgn * 0.5 * tf * r
        out.append(-math.atan2(vf_lat * math.cos(delta) - vlong * math.sin(delta),
                               vf_lat * math.sin(delta) + vlong * math.cos(delta)))
    for sgn in (-1.0, 1.0):
        out.append(-math.atan2(vy - lr * r, vx + sgn * 0.5 * tr * r))
    return np.array(out)


def wheel_plane_speeds(veh: Vehicle, vx, vy, r, delta) -> np.ndarray:
    lf, tf, tr = veh.lf_m, veh.track_front_m, veh.track_rear_m
    s, c = math.sin(delta), math.cos(delta)
    return np.array([(vy + lf * r) * s + (vx - 0.5 * tf * r) * c,
                     (vy + lf * r) * s + (vx + 0.5 * tf * r) * c,
                     vx - 0.5 * tr * r, vx + 0.5 * tr * r])


def cornering_stiffness(veh: Vehicle, mu0: float, vx, vy, r, delta, wheel_speed_radps, ax, ay,
                        bicycle: bool = False) -> np.ndarray:
    """C_alpha^non per wheel (fl, fr, rl, rr) [N/rad].

    bicycle=True: the bicycle model's assumptions (axle slip angle, static loads, no load
    transfer); the caller sums the pairs into axle stiffnesses.
    """
    c_alpha = np.array([veh.c_alpha_front_npr] * 2 + [veh.c_alpha_rear_npr] * 2)
    alpha = slip_angles(veh, vx, vy, r, delta, bicycle)
    v_wheel = wheel_plane_speeds(veh, vx, vy, r, delta)
    v_rot = np.asarray(wheel_speed_radps, dtype=float) * veh.wheel_radius_m
    denom = np.maximum(np.maximum(v_rot, v_wheel), 0.1)
    kappa = np.clip(np.abs(v_rot - v_wheel) / denom, 0.0, KAPPA_MAX)          # (B.25)
    fz = wheel_loads(veh, ax, ay, transfer=not bicycle)
    tan_a = np.tan(np.clip(alpha, -1.4, 1.4))
    mu = mu0 * (1.0 - veh.dugoff_e_r_spm * np.abs(v_wheel) * np.sqrt(kappa ** 2 + tan_a ** 2))
    mu = np.maximum(mu, 0.05 * mu0)
    slip = 2.0 * np.sqrt((veh.c_kappa_n * kappa) ** 2 + (c_alpha * tan_a) ** 2)
    with np.errstate(divide="ignore"):
        lam = np.where(slip > 1e-9, mu * fz * (1.0 - kappa) / np.maximum(slip, 1e-300), np.inf)
    f = np.where(lam < 1.0, lam * (2.0 - lam), 1.0)
    return c_alpha * f / (1.0 - kappa)
