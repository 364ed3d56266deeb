"""The project's OCP rebuilt with acados, the worker side of `hil solver-bench --against acados`.

This module runs only inside the benchmark's own environment (tools/acados_bench.py creates
it under the build cache: comma-deps-acados with its own casadi and HPIPM), never in the
project's, as a subprocess that only builds:  python -m tools.acados_ocp BUILD_DIR CONTROLLER
It prints one JSON line: the solver library, the model name and HPIPM's mu0 (an option acados
takes at run time). The solves run in the bench's process (tools/acados_native.py).

The same problem as ecu.ocp, from the project's own code: the RK4 map F of ecu.ocp.build_nlp
as DISCRETE dynamics, the stage costs of ecu.stagewise (EXTERNAL cost with their Gauss-Newton
Hessian as the custom Hessian), the soft path rows (minus the stage's slack control) as h <= 0
on stages 1..N-1, the same boxes; SQP-RTI, partial condensing at N2 = N, HPIPM with the
project's mode, tolerance, mu0 and iteration cap, no QP warm start.
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
from pathlib import Path

import numpy as np

BIG = 1e9     # stand-in for an open side of a two-sided acados row or box


def _acados_paths() -> None:
    """The wheel is an install tree, not a source checkout: tell acados_template where it is."""
    import importlib.util
    pkg = Path(importlib.util.find_spec("acados").origin).parent
    os.environ.setdefault("ACADOS_SOURCE_DIR", str(pkg / "install"))
    os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", str(pkg / "acados_template"))
    tera = pkg / "install" / "bin" / "t_renderer"
    if not os.access(tera, os.X_OK):
        tera.chmod(0o755)


def build(build_dir: Path, name: str = "planar"):
    _acados_paths()
    import casadi as ca
    from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

    from ecu import layout as L
    from ecu.calibration import load_tuning, load_vehicle
    from ecu.ocp import build_nlp
    from ecu.stagewise import N_REFS, stage_functions
    tun = load_tuning()
    nlp = build_nlp(name, load_vehicle(), tun)
    lay = nlp["layout"]
    fn = stage_functions(nlp, tun)
    x, u = ca.SX.sym("x", lay.nx), ca.SX.sym("u", lay.nu)
    pa = ca.SX.sym("p", lay.np + N_REFS)        # the online data and the stage's reference
    p, q = pa[:lay.np], pa[lay.np:]
    ux = ca.vertcat(u, x)                        # acados' order of the custom Hessian

    model = AcadosModel()
    model.name = "hil_" + name.replace("-", "_")
    model.x, model.u, model.p = x, u, pa
    model.disc_dyn_expr = nlp["F"](x, u, p)
    # acados scales the stage costs (not the terminal one) by the interval length: undo it
    ts = L.TS
    f_stage = fn["cost"](x, u, q)[0] / ts
    f_first = fn["first"](x, u)[0] / ts
    f_term = fn["terminal"](x, q)[0]
    model.cost_expr_ext_cost = f_stage
    model.cost_expr_ext_cost_custom_hess = ca.hessian(f_stage, ux)[0]
    model.cost_expr_ext_cost_0 = f_first
    model.cost_expr_ext_cost_custom_hess_0 = ca.hessian(f_first, ux)[0]
    model.cost_expr_ext_cost_e = f_term
    model.cost_expr_ext_cost_custom_hess_e = ca.hessian(f_term, x)[0]
    model.con_h_expr = nlp["path"](x, u, p)

    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = lay.N
    ocp.parameter_values = np.zeros(lay.np + N_REFS)
    ocp.cost.cost_type = ocp.cost.cost_type_0 = ocp.cost.cost_type_e = "EXTERNAL"
    xl, xu = lay.state_bounds()
    idx = np.flatnonzero(np.isfinite(xl) | np.isfinite(xu))
    ocp.constraints.idxbx, ocp.constraints.idxbx_e = idx, idx
    ocp.constraints.lbx = ocp.constraints.lbx_e = np.where(np.isfinite(xl[idx]), xl[idx], -BIG)
    ocp.constraints.ubx = ocp.constraints.ubx_e = np.where(np.isfinite(xu[idx]), xu[idx], BIG)
    ul, uu = lay.control_bounds()
    ocp.constraints.idxbu = np.arange(lay.nu)
    ocp.constraints.lbu, ocp.constraints.ubu = ul, np.where(np.isfinite(uu), uu, BIG)
    ocp.constraints.x0 = np.zeros(lay.nx)
    ocp.constraints.lh, ocp.constraints.uh = np.full(lay.npath, -BIG), np.zeros(lay.npath)
    s, o = tun.solver, ocp.solver_options
    o.tf = lay.N * ts
    o.integrator_type = "DISCRETE"
    o.nlp_solver_type = "SQP_RTI"
    o.hessian_approx = "GAUSS_NEWTON"
    o.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    o.qp_solver_cond_N = lay.N
    o.hpipm_mode = str(s["hpipm_mode"]).upper()
    o.qp_solver_iter_max = int(s["hpipm_iter_max"])
    o.qp_solver_tol_stat = o.qp_solver_tol_eq = o.qp_solver_tol_ineq = float(s["hpipm_tol"])
    o.qp_solver_tol_comp = float(s["hpipm_tol_comp"])
    o.qp_solver_warm_start = 0
    o.print_level = 0
    build_dir.mkdir(parents=True, exist_ok=True)
    ocp.code_export_directory = str(build_dir / "c_generated_code")
    cwd = os.getcwd()
    os.chdir(build_dir)                    # acados writes its json and build files in the working directory
    try:
        with open(build_dir / ".lock", "w") as lock, open(os.devnull, "w") as quiet, _stdout_to(quiet):
            fcntl.flock(lock, fcntl.LOCK_EX)
            fresh = not (build_dir / ".built").exists()     # the directory is per solver cache key
            solver = AcadosOcpSolver(ocp, json_file=str(build_dir / "acados_ocp.json"), build=fresh, generate=fresh)
            (build_dir / ".built").touch()
    finally:
        os.chdir(cwd)
    return solver, lay


class _stdout_to:
    """Send fd 1 elsewhere while acados builds (make and the renderer print there; stdout is our channel)."""

    def __init__(self, f):
        self.f = f

    def __enter__(self):
        sys.stdout.flush()
        self.saved = os.dup(1)
        os.dup2(self.f.fileno(), 1)

    def __exit__(self, *exc):
        sys.stdout.flush()
        os.dup2(self.saved, 1)
        os.close(self.saved)


def main(argv) -> int:
    """Build (or find the cached build) and say where the solver library is; the bench process
    loads it itself (tools/acados_native.py), so nothing is solved here."""
    build_dir, name = Path(argv[0]), argv[1]
    solver, lay = build(build_dir, name)
    model = "hil_" + name.replace("-", "_")
    lib = build_dir / "c_generated_code" / f"libacados_ocp_solver_{model}.so"
    if not lib.exists():
        raise SystemExit(f"no {lib} after the acados build")
    from ecu.calibration import load_tuning
    mu0 = load_tuning().solver.get("hpipm_mu0")
    print(json.dumps({"ready": True, "lib": str(lib), "model": model, "mu0": mu0}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
