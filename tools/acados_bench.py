"""`hil solver-bench --against acados`: the same OCP built with acados, replayed interleaved.

acados is the reference for generated NMPC solvers. Its wheel (comma-deps-acados, the
version ecu/blasfeo.py pins) carries its own casadi and its own libhpipm.so and
libblasfeo.so under the same sonames as the ones the project's solver loads, so it never
enters the project's environment nor the project's linker namespace:

- the environment: a venv of the benchmark's own under the build cache
  ($HIL_CACHE_DIR/acados-env-VERSION), made on first use with pip from PyPI;
- the solver: tools/acados_ocp.py builds the project's OCP (the project's own model, RK4
  map, costs, rows, bounds and HPIPM options) with acados, in that venv, cached per
  solver cache key;
- the run: the bench process loads that solver itself, into a linker namespace of its own
  (tools/acados_native.py: dlmopen), so the two libhpipm.so never meet although both run in
  one process. Step i of the project and step i of acados run next to each other, the order
  alternating step by step, so both solvers meet the same load, the same inputs (x_0, p,
  the warm start) and, with 35 ms gaps, the same cold caches. Only the C calls are timed
  (perf_counter around each; acados' inputs are set stage by stage before its timed calls).
  (An earlier version ran acados in a subprocess fed over a pipe, so not in one process as
  the issue asks. In either design both QPs slow down together with the other jobs' load,
  up to 2x here (4x in one run of the last session), and the ratios hold;
  `*_preempted_solves` counts the solves the scheduler interrupted.)

The solutions differ most in the brake: at the configured tolerance (1e-4) up to 20 N m of
brake torque and 0.23 kN m/s of brake-torque rate at stage 0 (nominal replay, mu0 100): the
brake rates are the QP's flattest directions and retune 3's linear brake cost makes
Tb_cal >= 0 strongly active, so two IPMs stopped at 1e-4 stop at different points; with both
at 1e-8 the brake agrees within 0.43 N m and the steering within 3e-6 rad: the same problem.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sys
import time
import venv
from pathlib import Path

import numpy as np

from ecu import blasfeo, codegen
from ecu import layout as L
from tools import solver_bench
from tools.acados_ocp import BIG

READY_TIMEOUT_S = 900.0     # the first acados build (render, compile the model functions and the solver)


class RivalError(RuntimeError):
    """The acados side could not be set up or failed during the run."""


def environment(root: Path, say) -> Path:
    """The python of the benchmark's own acados venv (made once, under a lock)."""
    env = root / f"acados-env-{blasfeo.VERSION}"
    python = env / "bin" / "python"
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".acados-env.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (env / ".ready").exists():
            return python
        say(f"creating the benchmark's own environment for acados at {env} (once; pip from PyPI) ...")
        venv.EnvBuilder(with_pip=True, clear=True).create(env)
        r = subprocess.run([str(python), "-m", "pip", "install", "--quiet", f"{blasfeo.PACKAGE}=={blasfeo.VERSION}", "numpy"],
                           capture_output=True, text=True, timeout=1200)
        if r.returncode != 0:
            tail = (r.stderr or r.stdout).strip().splitlines()[-1:]
            raise RivalError(f"pip install {blasfeo.PACKAGE}=={blasfeo.VERSION} into {env} failed: {tail}")
        (env / ".ready").write_text(blasfeo.VERSION + "\n")
    return python


def _library_dir(python: Path) -> Path:
    r = subprocess.run([str(python), "-c", "import acados, os; print(os.path.dirname(acados.__file__))"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RivalError(f"the acados environment has no acados package: {r.stderr.strip().splitlines()[-1:]}")
    return Path(r.stdout.strip()) / "install" / "lib"


def _prune(root: Path, controller: str, keep: Path) -> None:
    """Keep the newest codegen.KEEP_BUILDS acados builds of a controller (one per solver cache key)."""
    builds = sorted((d for d in root.glob(f"acados-{controller}-*") if d.is_dir() and d != keep),
                    key=lambda d: d.stat().st_mtime, reverse=True)
    for d in builds[codegen.KEEP_BUILDS - 1:]:
        shutil.rmtree(d, ignore_errors=True)


class AcadosRival:
    """The acados solver of `ctrl`'s problem in this process, fed the recorded steps."""

    def __init__(self, ctrl, steps: list, progress: bool = True):
        say = (lambda m: print(f"[solver-bench acados] {m}", file=sys.stderr, flush=True)) if progress else (lambda m: None)
        root = codegen.cache_root()
        python = environment(root, say)
        self.lay = lay = ctrl.layout
        build_dir = root / f"acados-{ctrl.name}-{codegen.cache_key(ctrl.name)}"
        build_dir.mkdir(parents=True, exist_ok=True)
        _prune(root, ctrl.name, keep=build_dir)
        say(f"building the {ctrl.name} OCP with acados in {build_dir} (cached) ...")
        lib_dir = _library_dir(python)
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]), LD_LIBRARY_PATH=str(lib_dir))
        log = build_dir / "worker.log"
        with open(log, "w") as log_file:
            try:
                r = subprocess.run([str(python), "-m", "tools.acados_ocp", str(build_dir), ctrl.name], stdout=subprocess.PIPE,
                                   stderr=log_file, text=True, env=env, timeout=READY_TIMEOUT_S)
            except subprocess.TimeoutExpired as exc:
                raise RivalError(f"the acados build took over {READY_TIMEOUT_S:.0f} s; {log}") from exc
        lines = r.stdout.strip().splitlines()
        hello = json.loads(lines[-1]) if r.returncode == 0 and lines else {}
        if not hello.get("ready"):
            tail = log.read_text().strip().splitlines()[-3:]
            raise RivalError(f"the acados build failed (rc {r.returncode}); {log}: {tail}")
        lib = Path(hello["lib"])
        from tools.acados_native import NamespaceError, NativeAcados, shim
        try:
            self.solver = NativeAcados(shim(build_dir, lib_dir, lib), lib, hello["model"], lay, hello["mu0"])
        except NamespaceError as exc:
            raise RivalError(str(exc)) from exc
        c = ctrl._c
        self.steps = []
        for step in steps:          # each step's inputs ready before the run: none of this is timed
            c.meas[:] = step.meas
            if c.online():
                raise RivalError("online() failed on a recorded step")
            self.steps.append(_inputs(lay, c.x0.copy(), c.p.copy(), step.w0, step.w0 + step.dw))
        ul, uu = lay.control_bounds()
        self._ul0, self._uu0 = ul.copy(), np.where(np.isfinite(uu), uu, BIG)
        self._ul0[lay.nc:] = self._uu0[lay.nc:] = 0.0           # no path rows on x_0: its slack is unused
        self._lh0, self._uh0 = np.full(lay.npath, -BIG), np.full(lay.npath, BIG)
        self.results = {}

    def solve(self, i: int, gap_s: float) -> None:
        """Step i: set the warm start, p and the stage-0 bounds (not timed), sleep gap_s, then
        the preparation and the feedback, each timed around its C call."""
        s, lay, a = self.steps[i], self.lay, self.solver
        for k in range(lay.N + 1):
            a.set_out(k, b"x", s["X"][k])
            a.set_params(k, s["P"][k])
            if k < lay.N:
                a.set_out(k, b"u", s["U"][k])
        for field, v in ((b"lbu", self._ul0), (b"ubu", self._uu0), (b"lh", self._lh0), (b"uh", self._uh0),
                         (b"lbx", s["x0"]), (b"ubx", s["x0"])):
            a.set_bounds(0, field, v)
        if gap_s > 0:
            time.sleep(gap_s)
        perf = time.perf_counter
        switches = solver_bench.involuntary_switches()
        t0 = perf()
        a.run_phase(1)
        t1 = perf()
        status = a.run_phase(2)
        t2 = perf()
        preempted = solver_bench.involuntary_switches() != switches
        Xs = np.array([a.get_out(k, b"x", lay.nx) for k in range(lay.N + 1)])
        Us = np.array([a.get_out(k, b"u", lay.nu) for k in range(lay.N)])
        ok = status == 0
        dX = np.abs(Xs - s["Xr"])
        r = {"prep_ms": (t1 - t0) * 1e3, "feedback_ms": (t2 - t1) * 1e3, "qp_ms": a.stat("time_qp") * 1e3,
             "qp_iter": a.qp_iterations(), "status": int(status), "preempted": preempted,
             "diff": float(np.max(np.abs(lay.join(Xs, Us) - s["w_ref"]))) if ok else float("inf"),
             "steer_diff_rad": float(dX[:, L.DELTA].max()) if ok else float("inf"),
             "brake_diff_nm": (float(dX[:, L.TB_CAL].max()) * L.TORQUE_SCALE_NM if lay.has_brakes else 0.0) if ok else float("inf")}
        self.results.setdefault(gap_s, []).append(r)
    def take(self, out: dict, regime: str) -> dict:
        """The figures of one regime into out (acados_* keys, ratios); returns its times per phase."""
        rs = self.results.pop(solver_bench.REGIMES[regime])
        t = {"prep": np.array([r["prep_ms"] for r in rs]), "feedback": np.array([r["feedback_ms"] for r in rs]),
             "qp": np.array([r["qp_ms"] for r in rs])}
        t["solve"] = t["prep"] + t["feedback"]
        solver_bench.summarise(out, f"acados_{regime}_", t)
        for stat in ("p50", "p99"):
            out[f"ratio_{regime}_{stat}"] = round(out[f"{regime}_solve_ms_{stat}"] / out[f"acados_{regime}_solve_ms_{stat}"], 3)
        it = np.array([r["qp_iter"] for r in rs])
        out["acados_qp_iterations_p50"] = float(np.median(it))
        out["acados_qp_iterations_max"] = int(it.max())
        out[f"acados_{regime}_preempted_solves"] = sum(r["preempted"] for r in rs)
        failed = sum(r["status"] != 0 for r in rs)
        out["acados_failed_solves"] = out.get("acados_failed_solves", 0) + failed
        for key, name in (("diff", "acados_max_solution_diff"), ("steer_diff_rad", "acados_max_steer_diff_rad"),
                          ("brake_diff_nm", "acados_max_brake_diff_nm")):
            out[name] = max(out.get(name, 0.0), max(r[key] for r in rs))
        return t

    def close(self) -> None:
        """The namespace stays mapped until the process ends (glibc cannot unload a dlmopen
        namespace holding its own libc safely)."""


def _inputs(lay, x0, p, w0, w_ref) -> dict:
    """acados' per-stage inputs of one recorded step: warm start, stage parameters (p and the
    stage's reference, ecu.ocp.stage_refs), x_0, and the recorded solution to compare with."""
    from ecu.ocp import stage_refs
    X, U = lay.split(w0)
    P = [np.ascontiguousarray(np.concatenate([p, np.array(stage_refs(p, max(k, 1)), dtype=float)])) for k in range(lay.N + 1)]
    Xr, _ = lay.split(w_ref)
    return {"X": [np.ascontiguousarray(x, dtype=float) for x in X], "U": [np.ascontiguousarray(u, dtype=float) for u in U],
            "P": P, "x0": np.ascontiguousarray(x0), "Xr": Xr, "w_ref": w_ref}
