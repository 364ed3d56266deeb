"""The optimal control problems (CasADi, build time only).

One function builds the NLP of any of the three controllers in the stage-wise shape of
ecu.layout; `rti_functions` splits one SQP real-time iteration on it into the preparation
(linearisation) and feedback (HPIPM QP) phases that ecu.codegen turns into C,
`sqp_rti_solver` is the same step as CasADi's sqpmethod, `reference_solver` IPOPT, both
for the tests.

Constraints (paper (7)-(18)):
  hard (bounds): speed (7), steering angle (10) and rate (11), brake torque (13)-(14) on
    both actual and commanded torque, brake torque rate (15)-(16) on the commanded rate.
    These can always be met: they are boxes on states the controls drive directly, and
    the runtime clamps the measured x_0 into them.
  soft (one slack s_k >= 0 per stage k = 1..N-1 relaxing all rows of that stage, cost
    l1*s + l2*s^2; rows normalised so 1.0 = 100 % of the limit):
    sideslip beta = vy/vx (8) and its rate (9), as (beta/beta_max)^2 <= 1 + s;
    g-g diagram (12), bicycles only (see below);
    the four Kamm circles (17) with the load transfer (22)-(23), planar only;
    ideal brake distribution (18), multiplied by the parameter ibd_on (1 only in
    straight-line pre-braking, so the row reads 0 <= s otherwise).
  These depend on the state the vehicle is already in (a measured beta, a friction
  demand the tyres cannot meet any more), so hard versions could make the QP infeasible.

The planar OCP has no g-g row: the Kamm circles imply it. All four wheels share the one
mu, the normal loads (22)-(23) sum to m g (the load transfers cancel), and m a is the
vector sum of the four wheel forces (rotated into the body frame, which keeps their
length), so |F_i| <= mu F_z,i on every wheel (F_z,i >= 0: no wheel lift) gives
m |a| <= sum |F_i| <= mu sum F_z,i = mu m g, which is (12). (With a slack s > 0 the rows
are relaxed by different amounts; the Kamm rows are the binding ones.)
tests/ecu/test_ocp_rows.py checks both facts on the model. The bicycles have no per-wheel
forces, so no Kamm circles, and keep the g-g row.

Solve time: dropping the g-g row (8 -> 7 rows per stage) took ~5 % off the planar p50,
the KPIs the same to 3 digits; the measurements are in the tuning log at the end of
ecu/config/controller.toml.
"""

from __future__ import annotations

import casadi as ca

from dbc import limits
from ecu import layout as L
from ecu.calibration import Tuning, Vehicle, load_tuning, load_vehicle
from ecu.models import MODELS

G = limits.GRAVITY_MPS2
IBD_TORQUE_SCALE_NM = 1000.0   # the row's unit; torques are already in kN m in the OCP


def _rk4(f, x, u, p, h, substeps):
    dt = h / substeps
    for _ in range(substeps):
        k1 = f(x, u, p)
        k2 = f(x + 0.5 * dt * k1, u, p)
        k3 = f(x + 0.5 * dt * k2, u, p)
        k4 = f(x + dt * k3, u, p)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _path_rows(lay: L.Layout, aux, x, u, p, veh: Vehicle):
    """The soft path rows of lay.path, in its order, each already minus its slack."""
    vx, vy = x[L.VX], x[L.VY]
    mu = p[L.P_MU]
    beta = vy / vx
    beta_rate = (aux["vy_dot"] * vx - vy * aux["vx_dot"]) / vx ** 2
    rows = {"beta": (beta / limits.SIDESLIP_MAX_RAD) ** 2 - 1,
            "beta_rate": (beta_rate / limits.SIDESLIP_RATE_MAX_RADPS) ** 2 - 1,
            "gg": (aux["ax"] ** 2 + aux["ay"] ** 2) / (mu * G) ** 2 - 1}
    if lay.has_brakes:
        for j, wheel in enumerate(("fl", "fr", "rl", "rr")):
            fz0 = aux["fz0"][j]
            rows["kamm_" + wheel] = ((aux["fx"][j] ** 2 + aux["fy"][j] ** 2) / (mu * fz0) ** 2
                                     - (aux["fz"][j] / fz0) ** 2)
        # (18) rear/(front+eps) <= phi/(1-phi), phi = l_f/L + h a_x/(g L), cleared of the division
        phi = veh.lf_m / veh.wheelbase_m + veh.cg_height_m * aux["ax"] / (G * veh.wheelbase_m)
        ts = L.TORQUE_SCALE_NM / IBD_TORQUE_SCALE_NM
        front = ts * (x[L.TB_ACT.start] + x[L.TB_ACT.start + 1]) + veh.ibd_epsilon_nm / IBD_TORQUE_SCALE_NM
        rear = ts * (x[L.TB_ACT.start + 2] + x[L.TB_ACT.start + 3])
        rows["ibd"] = p[L.P_IBD] * (rear * (1 - phi) - phi * front)
    return [rows[name] - u[lay.nc + slack] for name, slack in lay.path]


def stage_refs(p, k: int) -> tuple:
    """(y_ref, psi_ref, r_ref, vx_ref, vx_weight) of stage k = 1..N from the online data."""
    return tuple(p[off + k - 1] for off in (L.P_YREF, L.P_PSIREF, L.P_RREF, L.P_VXREF, L.P_VXW))


def stage_residuals(lay: L.Layout, x, refs, w: dict, scale=1.0, y_weight=None):
    """The least-squares residuals on the state of one stage k >= 1 (refs = stage_refs(p, k))."""
    yref, psiref, rref, vxref, vxw = refs
    wy = w["y"] if y_weight is None else y_weight
    res = [ca.sqrt(wy * scale) * (x[L.Y] - yref),
           ca.sqrt(w["psi"] * scale) * (x[L.PSI] - psiref),
           ca.sqrt(w["yaw_rate"] * scale) * (x[L.R] - rref),
           ca.sqrt(w["road_wheel_angle"] * scale) * x[L.DELTA],
           ca.sqrt(w["vy"] * scale) * x[L.VY],
           ca.sqrt(vxw * scale) * (x[L.VX] - vxref)]
    if lay.has_brakes:
        kn = L.TORQUE_SCALE_NM  # weights are per (N m)^2, states in kN m
        res += [ca.sqrt(w["brake_torque_act"] * scale) * kn * x[L.TB_ACT.start + j] for j in range(4)]
        res += [ca.sqrt(w["brake_torque_cal"] * scale) * kn * x[L.TB_CAL.start + j] for j in range(4)]
    return res


def control_residuals(lay: L.Layout, u, w: dict, tun: Tuning):
    """The residuals on the controls and slacks of one stage k = 0..N-1."""
    res = [ca.sqrt(w["road_wheel_rate"]) * u[0]]
    if lay.has_brakes:
        res += [ca.sqrt(w["brake_torque_rate"]) * L.TORQUE_SCALE_NM * u[1 + j] for j in range(4)]
    res.append(ca.sqrt(tun.soft_l2) * u[lay.nc:])
    return res


def stage_linear_cost(lay: L.Layout, x, u, w: dict, tun: Tuning, with_state: bool):
    """The linear cost terms of one stage: the slack's exact penalty, and for k >= 1 the
    linear brake cost (it makes Tb_cal >= 0 a strongly active bound when braking does not
    pay; a purely quadratic cost has a zero multiplier there and the IPM then parks the
    torque ~tol above zero instead of at it)."""
    lin = tun.soft_l1 * ca.sum1(u[lay.nc:])
    if lay.has_brakes and with_state:
        lin = lin + w["brake_torque_l1"] * L.TORQUE_SCALE_NM * ca.sum1(x[L.TB_CAL])
    return lin


def build_nlp(name: str, veh: Vehicle | None = None, tun: Tuning | None = None):
    """dict(w, p, f, g, hess_gn, layout): the NLP of controller `name`, stage-wise."""
    veh = veh or load_vehicle()
    tun = tun or load_tuning()
    lay = L.layout(name)
    model = MODELS[name]
    w = tun.weights
    xs = ca.SX.sym("x", lay.nx)
    us = ca.SX.sym("u", lay.nu)
    ps = ca.SX.sym("p", lay.np)
    xdot, aux = model(xs, us, ps, veh)
    f_ode = ca.Function("f_ode", [xs, us, ps], [xdot])
    x_next = _rk4(f_ode, xs, us, ps, L.TS, int(tun.solver["integrator_substeps"]))
    F = ca.Function("F", [xs, us, ps], [x_next])
    path = ca.Function("path", [xs, us, ps], [ca.vertcat(*_path_rows(lay, aux, xs, us, ps, veh))])

    W = ca.MX.sym("w", lay.nw)
    P = ca.MX.sym("p", lay.np)
    X = [W[lay.x_index(k): lay.x_index(k) + lay.nx] for k in range(lay.N + 1)]
    U = [W[lay.u_index(k): lay.u_index(k) + lay.nu] for k in range(lay.N)]
    g, res, lin = [], [], 0
    for k in range(lay.N):
        g.append(X[k + 1] - F(X[k], U[k], P))
        if k > 0:
            g.append(path(X[k], U[k], P))
            res += stage_residuals(lay, X[k], stage_refs(P, k), w)
        res += control_residuals(lay, U[k], w, tun)
        lin = lin + stage_linear_cost(lay, X[k], U[k], w, tun, with_state=k > 0)
    res += stage_residuals(lay, X[lay.N], stage_refs(P, lay.N), w, scale=w["terminal_scale"], y_weight=w["terminal_y"])
    r = ca.vertcat(*res)
    f = ca.sumsqr(r) + lin
    g = ca.vertcat(*g)
    Jr = ca.jacobian(r, W)
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", lay.ng)
    hess_gn = ca.Function("nlp_hess_l", [W, P, lam_f, lam_g], [ca.triu(2 * lam_f * ca.mtimes(Jr.T, Jr))],
                          ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
    assert g.shape[0] == lay.ng
    return dict(w=W, p=P, f=f, g=g, hess_gn=hess_gn, layout=lay, F=F, path=path, residuals=r)


def hpipm_options(lay: L.Layout, tun: Tuning) -> dict:
    """The HPIPM QP options of one SQP-RTI step: the OCP's stage structure and the tuning."""
    s = tun.solver
    tol = float(s["hpipm_tol"])
    return {
        "N": lay.N, "nx": [lay.nx] * (lay.N + 1), "nu": [lay.nu] * lay.N + [0],
        "ng": [0] + [lay.npath] * (lay.N - 1) + [0], "error_on_fail": False,
        "hpipm": {"mode": s["hpipm_mode"], "iter_max": int(s["hpipm_iter_max"]),
                  "res_g_max": tol, "res_b_max": tol, "res_d_max": tol, "res_m_max": float(s["hpipm_tol_comp"]),
                  "warm_start": 0, **({"mu0": float(s["hpipm_mu0"])} if "hpipm_mu0" in s else {})},
    }


def rti_functions(name: str, veh: Vehicle | None = None, tun: Tuning | None = None):
    """The SQP real-time iteration split in its two phases (Diehl's RTI), which ecu.codegen
    generates to C:

    prep(w, p) -> (h, grad, a, lba, uba, lbx, ubx, f): the preparation phase, everything that
      needs only the linearisation point w and the online data p: the Gauss-Newton Hessian
      h = 2 J_r' J_r, the cost gradient, the constraint Jacobian a = dg/dw, and the bounds of
      the step dw (lbg - g(w), ubw - w, ...), f the cost at w. The most expensive function
      evaluations of a step, done before the tick.
    qp(h, g, a, lba, uba, lbx, ubx, ...) -> (x = dw, cost, lam_a, lam_x): the feedback phase,
      HPIPM on the stage-wise QP, after the tick; the measured x_0 enters only as the bounds
      of the first block of dw (x_0 - w_0 on both sides).
    cost_gradient(w, p) -> grad: the prep's gradient alone, for a newer p at the tick.
    One prep + one qp with w_0 = x_0 is one full step of the sqpmethod solver below (no line
    search) on the same QP; the generated qp boxes only the bounded variables (ecu/codegen_patch.py
    patch 7), so the two agree to the QP tolerance, which tests/ecu/test_rti.py checks with both
    solved tightly; the new multipliers are lam_a and lam_x (delta form).
    """
    from ecu.stagewise import prep_functions  # it builds on this module's stage terms
    tun = tun or load_tuning()
    nlp = build_nlp(name, veh, tun)
    lay = nlp["layout"]
    prep, cost_gradient = prep_functions(nlp, tun)
    qp = ca.conic("qp", "hpipm", {"h": prep.sparsity_out("h"), "a": prep.sparsity_out("a")}, hpipm_options(lay, tun))
    return prep, qp, cost_gradient, nlp


def sqp_rti_solver(name: str, veh: Vehicle | None = None, tun: Tuning | None = None, fname: str = "solver",
                   qp_tol: float | None = None, qp_iter_max: int = 100):
    """The same step as CasADi's sqpmethod (one iteration, full step, HPIPM): the reference
    rti_functions is checked against in tests/ecu/test_rti.py; qp_tol replaces the QP's four
    tolerances (and qp_iter_max its iteration cap) to solve the QP tightly."""
    tun = tun or load_tuning()
    nlp = build_nlp(name, veh, tun)
    s = tun.solver
    qp_opts = hpipm_options(nlp["layout"], tun)
    if qp_tol is not None:
        qp_opts["hpipm"].update({k: qp_tol for k in ("res_g_max", "res_b_max", "res_d_max", "res_m_max")},
                                iter_max=qp_iter_max)
    opts = {
        "qpsol": "hpipm", "max_iter": 1, "max_iter_ls": 0,
        "hess_lag": nlp["hess_gn"], "calc_lam_p": False, "expand": bool(s["expand"]),
        "print_header": False, "print_iteration": False, "print_status": False, "print_time": False,
        "error_on_fail": False, "qpsol_options": qp_opts,
    }
    solver = ca.nlpsol(fname, "sqpmethod", {"x": nlp["w"], "p": nlp["p"], "f": nlp["f"], "g": nlp["g"]}, opts)
    return solver, nlp


def reference_solver(name: str, veh: Vehicle | None = None, tun: Tuning | None = None):
    """The same NLP solved to convergence by IPOPT (exact Hessian), for the tests."""
    nlp = build_nlp(name, veh, tun)
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-10,
            "ipopt.acceptable_tol": 1e-8, "ipopt.max_iter": 500, "ipopt.sb": "yes"}
    solver = ca.nlpsol("ref_" + name.replace("-", "_"), "ipopt",
                       {"x": nlp["w"], "p": nlp["p"], "f": nlp["f"], "g": nlp["g"]}, opts)
    return solver, nlp
