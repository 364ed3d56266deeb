"""`hil solver-bench --against acados`: the same OCP built with acados, replayed interleaved.

acados is the reference for generated NMPC solvers. Its wheel (comma-deps-acados, the
version ecu/blasfeo.py pins) carries its own casadi and its own libhpipm.so and
libblasfeo.so under the same sonames as the ones the project's solver loads, so it never
enters the project's environment or process:

- the environment: a venv of the benchmark's own under the build cache
  ($HIL_CACHE_DIR/acados-env-VERSION), made on first use with pip from PyPI;
- the solver: tools/acados_ocp.py builds the project's OCP (the project's own model, RK4
  map, costs, rows, bounds and HPIPM options) with acados, in that venv, cached per
  solver cache key;
- the run: that solver lives in a subprocess with its own dynamic linker namespace, so
  the two libhpipm.so never meet. The bench process sends it "solve step i" and runs the
  project's step i next to it, the order alternating step by step, so both solvers meet
  the same load, the same inputs (x_0, p, the warm start) and, with 35 ms gaps, the
  same cold caches. Each process times only its own C calls (perf_counter around them,
  the stage-wise setting of acados' inputs before the timed calls), so the pipe and the
  other solver's work are in no one's figures.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np

from ecu import blasfeo, codegen
from tools import solver_bench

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
    """The acados solver of `ctrl`'s problem in its subprocess, fed the recorded steps."""

    def __init__(self, ctrl, steps: list, progress: bool = True):
        say = (lambda m: print(f"[solver-bench acados] {m}", file=sys.stderr, flush=True)) if progress else (lambda m: None)
        root = codegen.cache_root()
        python = environment(root, say)
        self.lay = ctrl.layout
        build_dir = root / f"acados-{ctrl.name}-{codegen.cache_key(ctrl.name)}"
        build_dir.mkdir(parents=True, exist_ok=True)
        c = ctrl._c
        x0, p = [], []
        for step in steps:
            c.meas[:] = step.meas
            if c.online():
                raise RivalError("online() failed on a recorded step")
            x0.append(c.x0.copy())
            p.append(c.p.copy())
        inputs = build_dir / f"inputs-{os.getpid()}.npz"
        np.savez(inputs, x0=np.array(x0), p=np.array(p), w0=np.array([s.w0 for s in steps]),
                 w_ref=np.array([s.w0 + s.dw for s in steps]))
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]), OPENBLAS_NUM_THREADS="1",
                   LD_LIBRARY_PATH=str(_library_dir(python)))
        self._log = build_dir / "worker.log"
        _prune(root, ctrl.name, keep=build_dir)
        say(f"building the {ctrl.name} OCP with acados in {build_dir} (cached) ...")
        self._log_file = open(self._log, "w")
        self._proc = subprocess.Popen([str(python), "-m", "tools.acados_ocp", str(build_dir), str(inputs), ctrl.name],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log_file,
                                      text=True, env=env)
        self._inputs = inputs
        hello = self._read()
        if not hello.get("ready"):
            raise RivalError(f"the acados worker did not start: {hello}")
        self.results = {}

    def _read(self) -> dict:
        line = self._proc.stdout.readline()
        if not line:
            self._proc.wait(5)
            tail = self._log.read_text().strip().splitlines()[-3:] if self._log.exists() else []
            raise RivalError(f"the acados worker stopped (rc {self._proc.returncode}); {self._log}: {tail}")
        return json.loads(line)

    def solve(self, i: int, gap_s: float) -> None:
        self._proc.stdin.write(f"solve {i} {gap_s}\n")
        self._proc.stdin.flush()
        self.results.setdefault(gap_s, []).append(self._read())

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
        failed = sum(r["status"] != 0 for r in rs)
        out["acados_failed_solves"] = out.get("acados_failed_solves", 0) + failed
        for key, name in (("diff", "acados_max_solution_diff"), ("steer_diff_rad", "acados_max_steer_diff_rad"),
                          ("brake_diff_nm", "acados_max_brake_diff_nm")):
            out[name] = max(out.get(name, 0.0), max(r[key] for r in rs))
        return t

    def close(self) -> None:
        try:
            if self._proc.poll() is None:
                self._proc.stdin.write("quit\n")
                self._proc.stdin.flush()
                self._proc.wait(10)
        except (OSError, subprocess.TimeoutExpired):
            self._proc.kill()
        self._log_file.close()
        self._inputs.unlink(missing_ok=True)
