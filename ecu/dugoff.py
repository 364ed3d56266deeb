"""Dugoff-scaled cornering stiffness from measured signals (docs/models.md §3.4; paper Appendix B, (B.15)-(B.25)).

The prediction models use F_y = C_alpha^non * alpha with C_alpha^non = C_alpha f(lambda)/(1-kappa)
held constant over the horizon: it needs the wheel speeds (slip ratio kappa), which are
measured but not prediction states, so it is evaluated here each cycle and passed to the
solver as online data. Written against numpy's names with an `xp` namespace (numpy by
default): ecu.online also runs it on CasADi symbols, which become generated C.
"""

from __future__ import annotations

import numpy as np

from dbc import limits
from ecu.calibration import Vehicle

KAPPA_MAX = 0.95     # keeps 1/(1-kappa) finite on a locked wheel
FZ_MIN_FRACTION = 0.05  # a lifted wheel keeps a sliver of load (and of stiffness)
SLIP_MIN = 1e-9         # below this combined slip the tyre is linear (Dugoff's lambda -> inf)


def wheel_loads(veh: Vehicle, ax: float, ay: float, transfer: bool = True, xp=np) -> np.ndarray:
    """(22)-(23) quasi-static loads (fl, fr, rl, rr) [N] from measured accelerations."""
    g = limits.GRAVITY_MPS2
    fz0 = np.array(veh.static_wheel_loads_n(g))
    if not transfer:
        return xp.asarray(fz0)
    gf, gr = veh.lateral_transfer_gains(g)
    m = veh.mass_kg
    fzx = m * ax * veh.cg_height_m / (2.0 * veh.wheelbase_m)
    fz = xp.asarray(fz0) + xp.array([-fzx - m * ay * gf, -fzx + m * ay * gf, fzx - m * ay * gr, fzx + m * ay * gr])
    return xp.maximum(fz, xp.asarray(FZ_MIN_FRACTION * fz0))


def slip_angles(veh: Vehicle, vx, vy, r, delta, bicycle: bool = False, xp=np) -> np.ndarray:
    lf, lr, tf, tr = veh.lf_m, veh.lr_m, veh.track_front_m, veh.track_rear_m
    if bicycle:
        af = delta - xp.arctan2(vy + lf * r, vx)
        ar = -xp.arctan2(vy - lr * r, vx)
        return xp.array([af, af, ar, ar])
    # (B.21)-(B.24); the front wheel frame rotated by delta
    vf_lat = vy + lf * r
    out = []
    for sgn in (-1.0, 1.0):
        vlong = vx + sgn * 0.5 * tf * r
        out.append(-xp.arctan2(vf_lat * xp.cos(delta) - vlong * xp.sin(delta),
                               vf_lat * xp.sin(delta) + vlong * xp.cos(delta)))
    for sgn in (-1.0, 1.0):
        out.append(-xp.arctan2(vy - lr * r, vx + sgn * 0.5 * tr * r))
    return xp.array(out)


def wheel_plane_speeds(veh: Vehicle, vx, vy, r, delta, xp=np) -> np.ndarray:
    lf, tf, tr = veh.lf_m, veh.track_front_m, veh.track_rear_m
    s, c = xp.sin(delta), xp.cos(delta)
    return xp.array([(vy + lf * r) * s + (vx - 0.5 * tf * r) * c,
                     (vy + lf * r) * s + (vx + 0.5 * tf * r) * c,
                     vx - 0.5 * tr * r, vx + 0.5 * tr * r])


def cornering_stiffness(veh: Vehicle, mu0: float, vx, vy, r, delta, wheel_speed_radps, ax, ay,
                        bicycle: bool = False, xp=np) -> np.ndarray:
    """C_alpha^non per wheel (fl, fr, rl, rr) [N/rad].

    bicycle=True: the bicycle model's assumptions (axle slip angle, static loads, no load
    transfer); the caller sums the pairs into axle stiffnesses.
    """
    c_alpha = xp.asarray(np.array([veh.c_alpha_front_npr] * 2 + [veh.c_alpha_rear_npr] * 2))
    alpha = slip_angles(veh, vx, vy, r, delta, bicycle, xp=xp)
    v_wheel = wheel_plane_speeds(veh, vx, vy, r, delta, xp=xp)
    v_rot = xp.asarray(wheel_speed_radps, dtype=float) * veh.wheel_radius_m
    denom = xp.maximum(xp.maximum(v_rot, v_wheel), 0.1)
    kappa = xp.clip(xp.abs(v_rot - v_wheel) / denom, 0.0, KAPPA_MAX)          # (B.25)
    fz = wheel_loads(veh, ax, ay, transfer=not bicycle, xp=xp)
    tan_a = xp.tan(xp.clip(alpha, -1.4, 1.4))
    mu = mu0 * (1.0 - veh.dugoff_e_r_spm * xp.abs(v_wheel) * xp.sqrt(kappa ** 2 + tan_a ** 2))
    mu = xp.maximum(mu, 0.05 * mu0)
    slip = 2.0 * xp.sqrt((veh.c_kappa_n * kappa) ** 2 + (c_alpha * tan_a) ** 2)
    # lambda = inf (full stiffness) at zero slip; written without the division by zero
    lam = mu * fz * (1.0 - kappa) / xp.maximum(slip, SLIP_MIN)
    f = xp.where(slip > SLIP_MIN, xp.where(lam < 1.0, lam * (2.0 - lam), 1.0), 1.0)
    return c_alpha * f / (1.0 - kappa)
