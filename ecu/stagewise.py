"""The preparation phase of an RTI step built stage by stage (CasADi, build time only).

The NLP of ecu.ocp is one function of the whole horizon; differentiating it as one MX
graph (forward AD through RK4 in 19 directions, 173 KB of code) made the linearisation
0.27 ms of a 0.7 ms solve, and expanding it to one SX graph (1.5 MB of code) lost when
the caches are cold, as they are in the ECU. Here each stage's pieces are small SX
functions with their Jacobians and Hessians taken symbolically once, at build time:

  stage_dynamics(x, u, p) -> (F, -dF/dx, -dF/du)       the RK4 map and the gap's Jacobian
  stage_path(x, u, p)     -> (c, dc/dx, dc/du)          the soft path rows, stages 1..N-1
  stage_cost(x, u, q)     -> (f, grad, hess)            stages 1..N-1, over z = [x; u]
  first_cost(x, u)        -> (f, grad, hess)            stage 0 (controls and slack only)
  terminal_cost(x, q)     -> (f, grad, hess)            stage N

(q: the stage's reference, ecu.ocp.stage_refs). The MX functions `prep` and
`cost_gradient` call them once per stage, so the generated C holds one copy of each
stage function (a few KB that stay in the caches) called in a row of 30, and only copy
their blocks into the QP's sparse data. The residuals are affine in w, so each stage's
Hessian is its exact Gauss-Newton block 2 J_r' J_r (a constant but for the speed weight
of p), no longer a product of horizon-sized Jacobians.

Same NLP, same point, so the same QP as sqpmethod's up to rounding (tests/ecu/test_rti.py).
"""

from __future__ import annotations

import casadi as ca

from ecu import layout as L
from ecu.calibration import Tuning
from ecu.ocp import control_residuals, stage_linear_cost, stage_refs, stage_residuals

N_REFS = 5   # entries of ecu.ocp.stage_refs


def stage_functions(nlp: dict, tun: Tuning) -> dict:
    """The SX stage functions of the module docstring, from the NLP's own F and path."""
    lay, w = nlp["layout"], tun.weights
    xs, us = ca.SX.sym("x", lay.nx), ca.SX.sym("u", lay.nu)
    ps, qs = ca.SX.sym("p", lay.np), ca.SX.sym("q", N_REFS)
    z = ca.vertcat(xs, us)
    xn = nlp["F"](xs, us, ps)
    c = nlp["path"](xs, us, ps)

    def cost(name, f, args, var):
        hess, grad = ca.hessian(f, var)
        return ca.Function(name, args, [f, grad, hess])

    def sumsq(res):
        return ca.sumsqr(ca.vertcat(*res))

    f_u = sumsq(control_residuals(lay, us, w, tun))
    f_stage = (sumsq(stage_residuals(lay, xs, [qs[i] for i in range(N_REFS)], w)) + f_u
               + stage_linear_cost(lay, xs, us, w, tun, with_state=True))
    f_first = f_u + stage_linear_cost(lay, xs, us, w, tun, with_state=False)
    f_term = sumsq(stage_residuals(lay, xs, [qs[i] for i in range(N_REFS)], w,
                                   scale=w["terminal_scale"], y_weight=w["terminal_y"]))
    return {
        "dynamics": ca.Function("stage_dynamics", [xs, us, ps], [xn, -ca.jacobian(xn, xs), -ca.jacobian(xn, us)]),
        "path": ca.Function("stage_path", [xs, us, ps], [c, ca.jacobian(c, xs), ca.jacobian(c, us)]),
        "cost": cost("stage_cost", f_stage, [xs, us, qs], z),
        "first": cost("first_cost", f_first, [xs, us], z),
        "terminal": cost("terminal_cost", f_term, [xs, qs], xs),
    }


def _costs(fn: dict, lay: L.Layout, X, U, P):
    """[(f, grad, hess)] of stages 0..N, each over its block of w."""
    out = [fn["first"](X[0], U[0])]
    for k in range(1, lay.N):
        out.append(fn["cost"](X[k], U[k], ca.vertcat(*stage_refs(P, k))))
    out.append(fn["terminal"](X[lay.N], ca.vertcat(*stage_refs(P, lay.N))))
    return out


def _jacobian(lay: L.Layout, dyn: list, path: list):
    """dg/dw from the stage blocks, rows in ecu.layout's g order."""
    nx, nw = lay.nx, lay.nw
    eye = ca.MX(ca.DM.eye(nx))
    rows = []
    for k in range(lay.N):
        _, ax, au = dyn[k]
        block = [ca.horzcat(ax, au, eye)]
        if k > 0:
            _, cx, cu = path[k - 1]
            block.append(ca.horzcat(cx, cu, ca.MX(lay.npath, nx)))
        block = ca.vertcat(*block)
        left, right = lay.x_index(k), nw - lay.x_index(k + 1) - nx
        rows.append(ca.horzcat(ca.MX(block.shape[0], left), block, ca.MX(block.shape[0], right)))
    return ca.vertcat(*rows)


def prep_functions(nlp: dict, tun: Tuning):
    """(prep, cost_gradient) with the signatures of ecu.ocp.rti_functions, stage by stage."""
    lay = nlp["layout"]
    fn = stage_functions(nlp, tun)
    W, P = ca.MX.sym("w", lay.nw), ca.MX.sym("p", lay.np)
    X = [W[lay.x_index(k): lay.x_index(k) + lay.nx] for k in range(lay.N + 1)]
    U = [W[lay.u_index(k): lay.u_index(k) + lay.nu] for k in range(lay.N)]
    dyn = [fn["dynamics"](X[k], U[k], P) for k in range(lay.N)]
    path = [fn["path"](X[k], U[k], P) for k in range(1, lay.N)]
    costs = _costs(fn, lay, X, U, P)
    g = []
    for k in range(lay.N):
        g.append(X[k + 1] - dyn[k][0])
        if k > 0:
            g.append(path[k - 1][0])
    g = ca.vertcat(*g)
    f = sum(c[0] for c in costs[1:]) + costs[0][0]
    grad = ca.densify(ca.vertcat(*[c[1] for c in costs]))
    h = ca.diagcat(*[c[2] for c in costs])
    a = _jacobian(lay, dyn, path)
    lbw, ubw = lay.w_bounds()
    lbg, ubg = lay.g_bounds()
    prep = ca.Function("prep", [W, P], [h, grad, a, lbg - g, ubg - g, lbw - W, ubw - W, f],
                       ["w", "p"], ["h", "grad", "a", "lba", "uba", "lbx", "ubx", "f"])
    grad_only = ca.densify(ca.vertcat(*[c[1] for c in _costs(fn, lay, X, U, P)]))
    cost_gradient = ca.Function("cost_gradient", [W, P], [grad_only], ["w", "p"], ["grad"])
    return prep, cost_gradient
