"""The preparation phase of an RTI step built stage by stage (CasADi, build time only).

The NLP of ecu.ocp is one function of the whole horizon; differentiating it as one MX
graph (forward AD through RK4 in 19 directions, 173 KB of code) made the linearisation
0.27 ms of a 0.7 ms solve, and expanding it to one SX graph (1.5 MB of code) lost when
the caches are cold, as they are in the ECU. Here each stage's pieces are small SX
functions with their Jacobians and Hessians taken symbolically once, at build time:

  stage_jacobian(x, u, p) -> (F, c, block)   the RK4 map, the soft path rows and the stage's
                                              column block of dg/dw: [I 0; -dF/dz; dc/dz], z = [x; u]
  stage_cost(x, u, q)     -> (f, grad, hess)            stages 1..N-1, over z = [x; u]
  first_cost(x, u)        -> (f, grad, hess)            stage 0 (controls and slack only)
  terminal_cost(x, q)     -> (f, grad, hess)            stage N

(q: the stage's reference, ecu.ocp.stage_refs). The MX functions `prep` and
`cost_gradient` call them once per stage, so the generated C holds one copy of each
stage function (a few KB that stay in the caches) called in a row of 30, and only copy
their blocks, already in CCS order, into the QP's sparse data. The residuals are affine in w, so each stage's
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


def _nz(m):
    """The structural nonzeros of an SX matrix as a vector, in CCS order."""
    return ca.vertcat(*m.nonzeros())


def stage_functions(nlp: dict, tun: Tuning) -> dict:
    """The SX stage functions of the module docstring, from the NLP's own F and path, and the
    sparsity of the stage's column block of dg/dw (see _jacobian)."""
    lay, w = nlp["layout"], tun.weights
    xs, us = ca.SX.sym("x", lay.nx), ca.SX.sym("u", lay.nu)
    ps, qs = ca.SX.sym("p", lay.np), ca.SX.sym("q", N_REFS)
    z = ca.vertcat(xs, us)
    xn = nlp["F"](xs, us, ps)
    c = nlp["path"](xs, us, ps)
    eye = ca.horzcat(ca.SX.eye(lay.nx), ca.SX(lay.nx, lay.nu))
    block = ca.vertcat(eye, -ca.jacobian(xn, z), ca.jacobian(c, z))

    def cost(name, f, args, var):
        hess, grad = ca.hessian(f, var)
        return ca.Function(name, args, [f, grad, _nz(hess)]), hess.sparsity()

    def sumsq(res):
        return ca.sumsqr(ca.vertcat(*res))

    refs = [qs[i] for i in range(N_REFS)]
    f_u = sumsq(control_residuals(lay, us, w, tun))
    f_stage = sumsq(stage_residuals(lay, xs, refs, w)) + f_u + stage_linear_cost(lay, xs, us, w, tun, with_state=True)
    f_first = f_u + stage_linear_cost(lay, xs, us, w, tun, with_state=False)
    f_term = sumsq(stage_residuals(lay, xs, refs, w, scale=w["terminal_scale"], y_weight=w["terminal_y"]))
    fn = {"stage": ca.Function("stage_jacobian", [xs, us, ps], [xn, c, _nz(block)]), "block": block.sparsity()}
    fn["cost"], fn["cost_sp"] = cost("stage_cost", f_stage, [xs, us, qs], z)
    fn["first"], fn["first_sp"] = cost("first_cost", f_first, [xs, us], z)
    fn["terminal"], fn["terminal_sp"] = cost("terminal_cost", f_term, [xs, qs], xs)
    return fn


def _costs(fn: dict, lay: L.Layout, X, U, P):
    """[(f, grad, hess nonzeros)] of stages 0..N, each over its block of w."""
    out = [fn["first"](X[0], U[0])]
    for k in range(1, lay.N):
        out.append(fn["cost"](X[k], U[k], ca.vertcat(*stage_refs(P, k))))
    out.append(fn["terminal"](X[lay.N], ca.vertcat(*stage_refs(P, lay.N))))
    return out


def _gap_row(lay: L.Layout, k: int) -> int:
    """First row of gap_k in g = [gap_0, gap_1, path_1, ..., gap_{N-1}, path_{N-1}]."""
    return 0 if k == 0 else lay.nx + (k - 1) * (lay.nx + lay.npath)


def _jacobian(lay: L.Layout, block_sp, block_nz: list):
    """dg/dw from the stages' column blocks. The columns of stage k (x_k, u_k) meet the rows of
    gap_{k-1} (the identity on x_k), gap_k and path_k, in that order in g, so each column's
    nonzeros are the block's, in the block's order: the nonzeros of dg/dw are those of the
    blocks one after the other (x_0 without the gap_{-1} and path_0 rows, x_N only the
    identity), and the matrix is a plain concatenation, no sparse transposes."""
    nx = lay.nx
    brow, bcol = block_sp.get_triplet()
    rows, cols, nz = [], [], []
    for k in range(lay.N):
        keep = [i for i, r in enumerate(brow) if k > 0 or nx <= r < 2 * nx]
        offset = {0: _gap_row(lay, k - 1) if k > 0 else 0, 1: _gap_row(lay, k), 2: _gap_row(lay, k) + nx}
        for i in keep:
            part = 0 if brow[i] < nx else (1 if brow[i] < 2 * nx else 2)
            rows.append(offset[part] + brow[i] - part * nx)
            cols.append(lay.x_index(k) + bcol[i])
        nz.append(block_nz[k] if k > 0 else block_nz[k][keep])
    rows += [_gap_row(lay, lay.N - 1) + i for i in range(nx)]
    cols += [lay.x_index(lay.N) + i for i in range(nx)]
    nz.append(ca.MX(ca.DM.ones(nx)))
    sp = ca.Sparsity.triplet(lay.ng, lay.nw, rows, cols)
    r_sorted, c_sorted = sp.get_triplet()
    if sp.nnz() != len(rows) or list(r_sorted) != rows or list(c_sorted) != cols:
        raise AssertionError("stage blocks are not in dg/dw's column order")
    return ca.MX(sp, ca.vertcat(*nz))


def _hessian(lay: L.Layout, fn: dict, hess_nz: list):
    """The block-diagonal Gauss-Newton Hessian from the stages' blocks (CCS: one after the other)."""
    sps = [fn["first_sp"]] + [fn["cost_sp"]] * (lay.N - 1) + [fn["terminal_sp"]]
    sp = ca.diagcat(*[ca.DM(s, 1.0) for s in sps]).sparsity()
    return ca.MX(sp, ca.vertcat(*hess_nz))


def prep_functions(nlp: dict, tun: Tuning):
    """(prep, cost_gradient) with the signatures of ecu.ocp.rti_functions, stage by stage."""
    lay = nlp["layout"]
    fn = stage_functions(nlp, tun)
    W, P = ca.MX.sym("w", lay.nw), ca.MX.sym("p", lay.np)
    X = [W[lay.x_index(k): lay.x_index(k) + lay.nx] for k in range(lay.N + 1)]
    U = [W[lay.u_index(k): lay.u_index(k) + lay.nu] for k in range(lay.N)]
    stage = [fn["stage"](X[k], U[k], P) for k in range(lay.N)]
    costs = _costs(fn, lay, X, U, P)
    g = []
    for k in range(lay.N):
        g.append(X[k + 1] - stage[k][0])
        if k > 0:
            g.append(stage[k][1])
    g = ca.vertcat(*g)
    f = sum(c[0] for c in costs[1:]) + costs[0][0]
    grad = ca.vertcat(*[c[1] for c in costs])
    h = _hessian(lay, fn, [c[2] for c in costs])
    a = _jacobian(lay, fn["block"], [s[2] for s in stage])
    lbw, ubw = lay.w_bounds()
    lbg, ubg = lay.g_bounds()
    prep = ca.Function("prep", [W, P], [h, grad, a, lbg - g, ubg - g, lbw - W, ubw - W, f],
                       ["w", "p"], ["h", "grad", "a", "lba", "uba", "lbx", "ubx", "f"])
    grad_only = ca.vertcat(*[c[1] for c in _costs(fn, lay, X, U, P)])
    cost_gradient = ca.Function("cost_gradient", [W, P], [grad_only], ["w", "p"], ["grad"])
    return prep, cost_gradient
