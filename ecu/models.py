"""Prediction models (CasADi, build time only): planar double-track and two bicycles.

planar      docs/models.md §3.1, paper (B.1)-(B.14): 14 states (no x position, ecu.layout), lateral forces F_y = C_alpha^non * alpha
            with the Dugoff-scaled per-wheel stiffness as online data (docs/models.md §3.4),
            F_x = (T_e - T_b,act)/r_eff, first-order brake lags. Normal loads (22)-(23)
            only feed the constraints (no algebraic loop).
nl-bicycle  (D.1): axle stiffness C_alpha^non = sum of the axle's two Dugoff-scaled values.
lin-bicycle (C.1): constant axle stiffness from the calibration.

Every model returns (xdot, aux) with aux holding what the constraints need: body-frame
accelerations a_x = vx' - vy r, a_y = vy' + vx r, and for the planar model the per-wheel
F_x, F_y, F_z.
"""

from __future__ import annotations

import casadi as ca

from dbc import limits
from ecu import layout as L
from ecu.calibration import Vehicle

G = limits.GRAVITY_MPS2


def _unpack_p(p):
    c_alpha = [p[L.P_CALPHA + j] for j in range(4)]
    return c_alpha, p[L.P_DRIVE], p[L.P_MU]


def planar(x, u, p, veh: Vehicle):
    vx, vy, r, psi, delta = x[L.VX], x[L.VY], x[L.R], x[L.PSI], x[L.DELTA]
    # brake torques are in kN m inside the OCP (ecu.layout.TORQUE_SCALE_NM)
    tb_act_kn = [x[L.TB_ACT.start + j] for j in range(4)]
    tb_act = [L.TORQUE_SCALE_NM * t for t in tb_act_kn]
    tb_cal = [x[L.TB_CAL.start + j] for j in range(4)]
    d_delta = u[0]
    d_tb = [u[1 + j] for j in range(4)]
    c_alpha, drive, _mu = _unpack_p(p)
    lf, lr, tf, tr = veh.lf_m, veh.lr_m, veh.track_front_m, veh.track_rear_m
    m, izz = veh.mass_kg, veh.yaw_inertia_kgm2

    # (B.12) linear-in-alpha lateral forces with online stiffness
    alpha = [delta - (vy + lf * r) / (vx - 0.5 * tf * r),
             delta - (vy + lf * r) / (vx + 0.5 * tf * r),
             -(vy - lr * r) / (vx - 0.5 * tr * r),
             -(vy - lr * r) / (vx + 0.5 * tr * r)]
    fy = [c_alpha[j] * alpha[j] for j in range(4)]
    # (B.14) FWD: the measured drive torque split equally on the front wheels
    te = [0.5 * drive, 0.5 * drive, 0.0, 0.0]
    fx = [(te[j] - tb_act[j]) / veh.wheel_radius_m for j in range(4)]

    c, s = ca.cos(delta), ca.sin(delta)
    fxf, fyf = fx[0] + fx[1], fy[0] + fy[1]
    vx_dot = ((fxf * c - fyf * s + fx[2] + fx[3]) / m) + vy * r        # (B.1)
    vy_dot = ((fxf * s + fyf * c + fy[2] + fy[3]) / m) - vx * r        # (B.2)
    r_dot = (fxf * s * lf + fyf * c * lf - (fy[2] + fy[3]) * lr          # (B.3)
             + 0.5 * tf * (fx[1] - fx[0]) * c + 0.5 * tf * (fy[0] - fy[1]) * s
             + 0.5 * tr * (fx[3] - fx[2])) / izz
    lag = [veh.brake_lag_front_s, veh.brake_lag_front_s, veh.brake_lag_rear_s, veh.brake_lag_rear_s]
    xdot = ca.vertcat(
        vx_dot, vy_dot, r_dot, r,
        vx * ca.sin(psi) + vy * ca.cos(psi),
        d_delta,
        *[(tb_cal[j] - tb_act_kn[j]) / lag[j] for j in range(4)],
        *d_tb)

    ax = vx_dot - vy * r
    ay = vy_dot + vx * r
    # (22)-(23): quasi-static longitudinal and lateral load transfer
    Lwb = veh.wheelbase_m
    fz0 = veh.static_wheel_loads_n(G)
    gf, gr = veh.lateral_transfer_gains(G)
    fzx = m * ax * veh.cg_height_m / (2.0 * Lwb)
    fz = [fz0[0] - fzx - m * ay * gf, fz0[1] - fzx + m * ay * gf,
          fz0[2] + fzx - m * ay * gr, fz0[3] + fzx + m * ay * gr]
    aux = dict(ax=ax, ay=ay, vx_dot=vx_dot, vy_dot=vy_dot, fx=fx, fy=fy, fz=fz, fz0=fz0)
    return xdot, aux


def _bicycle(x, u, cf, cr, fxf, veh: Vehicle, linear: bool):
    vx, vy, r, psi, delta = x[L.VX], x[L.VY], x[L.R], x[L.PSI], x[L.DELTA]
    lf, lr = veh.lf_m, veh.lr_m
    m, izz = veh.mass_kg, veh.yaw_inertia_kgm2
    if linear:                                                           # (C.1)
        vx_dot = vy * r
        vy_dot = (-(cf + cr) / (m * vx) * vy + (lr * cr - lf * cf) / (m * vx) * r
                  - vx * r + cf / m * delta)
        r_dot = ((lr * cr - lf * cf) / (izz * vx) * vy
                 - (lr ** 2 * cr + lf ** 2 * cf) / (izz * vx) * r + lf * cf / izz * delta)
    else:                                                                # (D.1)
        af = delta - (vy + lf * r) / vx
        ar = -(vy - lr * r) / vx
        c, s = ca.cos(delta), ca.sin(delta)
        vx_dot = (fxf * c - cf * af * s) / m + vy * r
        vy_dot = (fxf * s + cf * af * c + cr * ar) / m - vx * r
        r_dot = ((fxf * s + cf * af * c) * lf - cr * ar * lr) / izz
    xdot = ca.vertcat(vx_dot, vy_dot, r_dot, r,
                      vx * ca.sin(psi) + vy * ca.cos(psi), u[0])
    aux = dict(ax=vx_dot - vy * r, ay=vy_dot + vx * r, vx_dot=vx_dot, vy_dot=vy_dot)
    return xdot, aux


def nl_bicycle(x, u, p, veh: Vehicle):
    c_alpha, drive, _mu = _unpack_p(p)
    return _bicycle(x, u, c_alpha[0] + c_alpha[1], c_alpha[2] + c_alpha[3],
                    drive / veh.wheel_radius_m, veh, linear=False)


def lin_bicycle(x, u, p, veh: Vehicle):
    return _bicycle(x, u, 2.0 * veh.c_alpha_front_npr, 2.0 * veh.c_alpha_rear_npr, 0.0, veh, linear=True)


MODELS = {"planar": planar, "nl-bicycle": nl_bicycle, "lin-bicycle": lin_bicycle}
