"""Generate, patch and compile the C solver of a controller; cache it by input hash.

    ecu.codegen.build("planar", progress=True, force=False) -> Path of the .so

The cache key is a hash of everything that shapes the binary: the model/OCP source
files, the config files' parsed contents, the CasADi version, the compiler and its flags, and the
patch version. Artifacts live in $HIL_CACHE_DIR (default ~/.cache/hil-nmpc), never in the
repository; a build goes to a temporary directory and is renamed into place, under a
file lock, so concurrent builders (parallel tests, two ECUs) are safe.

`artifact_dir` and `cache_key` import no CasADi: the runtime uses them to find a build.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib.metadata
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from functools import cache
from pathlib import Path

from ecu import blasfeo, calibration
from ecu import layout as L
from ecu.codegen_patch import PATCH_VERSION, apply_all

_ROOT = Path(__file__).resolve().parent
# every source file whose content changes the generated C
SOURCES = [_ROOT / f for f in ("models.py", "ocp.py", "stagewise.py", "layout.py", "calibration.py", "online.py", "dugoff.py",
                               "codegen_patch.py", "codegen_direct.py", "codegen_feedback.py", "codegen.py")] \
    + [_ROOT.parent / "dbc" / f for f in ("limits.py", "reference.py")]
def configs() -> list:
    """The configuration files that shape the solver: the selected calibration (HIL_ECU_CALIBRATION,
    read now) and the tuning."""
    return [calibration.calibration_file(), calibration.CONTROLLER_FILE]
LIB_NAME = "solver"   # C symbol prefix of the generated function
KEEP_BUILDS = 3       # builds kept per controller in the cache (the newest); older ones are pruned after a build


def cache_root() -> Path:
    env = os.environ.get("HIL_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "hil-nmpc"


def casadi_dir() -> Path:
    spec = importlib.util.find_spec("casadi")
    if spec is None or spec.origin is None:
        raise RuntimeError("casadi is not installed; it is needed to build the solver")
    return Path(spec.origin).parent


@cache
def _compiler_version(cc: str) -> str:
    try:
        return subprocess.run([cc, "-dumpfullversion"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cache_key(controller: str) -> str:
    L.layout(controller)  # validates the name
    tun = calibration.load_tuning()
    h = hashlib.sha256()
    h.update(f"controller={controller}\n".encode())
    for f in SOURCES:
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    for f in configs():  # parsed contents: comments and layout do not force a rebuild
        h.update(f.name.encode() + b"\0" + json.dumps(tomllib.loads(f.read_text()), sort_keys=True).encode())
    h.update(f"casadi={importlib.metadata.version('casadi')}\n".encode())
    cc = tun.build["cc"]
    h.update(f"cc={cc} {_compiler_version(cc)} flags={tun.build['cflags']}\n".encode())
    h.update(f"patch={PATCH_VERSION}\n".encode())
    h.update(f"blasfeo={'haswell-' + blasfeo.VERSION if blasfeo.wanted(_blasfeo_mode(tun)) else 'wheel'}\n".encode())
    return h.hexdigest()[:16]


def artifact_dir(controller: str) -> Path:
    return cache_root() / f"{controller}-{cache_key(controller)}"


def library_path(controller: str) -> Path:
    return artifact_dir(controller) / f"lib{LIB_NAME}.so"


def prune(controller: str, keep: int = KEEP_BUILDS) -> list:
    """Remove all but the `keep` newest builds of `controller` from the cache (by the time they
    were built); returns the removed directories. Each source or config change makes a new
    build, and nothing else ever removes one. A process that still runs a removed library keeps
    its mapping (Linux), and a later load of that key simply builds it again."""
    builds = sorted((d for d in cache_root().glob(f"{controller}-*") if (d / "meta.json").is_file()),
                    key=lambda d: (d / "meta.json").stat().st_mtime, reverse=True)
    removed = []
    for d in builds[keep:]:
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
    return removed


def _say(progress: bool, msg: str):
    if progress:
        print(msg, file=sys.stderr, flush=True)


def generate_c(controller: str, out_dir: Path, patch=apply_all) -> Path:
    """Generate and patch the C source of `controller` into out_dir; returns the .c path. One
    library, five entry points: prep, qp and cost_gradient (the two phases of an SQP real-time
    iteration, ecu.ocp.rti_functions), online (x_0 and p from a snapshot, ecu.online) and
    online_x0 (x_0 alone). `patch(src, boxes)`: the edits (tests give others)."""
    import casadi as ca  # build time only

    from ecu.ocp import rti_functions
    from ecu.online import casadi_function, prebrake_speed_weight
    tun = calibration.load_tuning()
    prep, qp, cost_gradient, _ = rti_functions(controller, tun=tun)
    out_dir.mkdir(parents=True, exist_ok=True)
    cg = ca.CodeGenerator(f"{LIB_NAME}.c", {"with_header": True})
    cg.add(prep)
    cg.add(qp)
    cg.add(cost_gradient)
    vx_weight = prebrake_speed_weight(controller, tun)
    cg.add(casadi_function(controller, calibration.load_vehicle(), vx_weight))
    cg.add(casadi_function(controller, calibration.load_vehicle(), vx_weight, fname="online_x0", x0_only=True))
    cg.generate(str(out_dir) + os.sep)
    c_file = out_dir / f"{LIB_NAME}.c"
    c_file.write_text(patch(c_file.read_text(), real_boxes(L.layout(controller))))
    return c_file


def _generate_in_child(controller: str, out_dir: Path) -> Path:
    """generate_c in a child process. Generating loads CasADi's HPIPM plugin and with it the wheel's
    generic libblasfeo.so.0; a solver loaded into that process afterwards binds to it, not to the tuned
    copy next to it (one soname): IPM p50 1.64 against 0.50 ms back to back here (docs/models.md §5). So the process that
    builds and then solves (Controller.load with build_if_missing, a campaign worker) stays clean."""
    code = "import sys; from pathlib import Path; from ecu.codegen import generate_c; generate_c(sys.argv[1], Path(sys.argv[2]))"
    path = os.pathsep.join(p for p in (str(_ROOT.parent), os.environ.get("PYTHONPATH", "")) if p)
    r = subprocess.run([sys.executable, "-c", code, controller, str(out_dir)], capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=path))
    if r.returncode != 0:
        raise RuntimeError(f"generating the C of {controller} failed:\n{r.stderr[-4000:]}")
    return out_dir / f"{LIB_NAME}.c"


def real_boxes(lay: L.Layout) -> tuple[list, list]:
    """(idxbx, idxbu): per stage k = 0..N, the states and controls HPIPM boxes (codegen_patch
    patch 7): those with a finite bound in lay.w_bounds(), and all of x_0 (pinned each solve)."""
    import numpy as np
    lbw, ubw = lay.w_bounds()
    finite = np.isfinite(lbw) | np.isfinite(ubw)
    idxbx = [list(range(lay.nx))] + [[i for i in range(lay.nx) if finite[lay.x_index(k) + i]] for k in range(1, lay.N + 1)]
    idxbu = [[i for i in range(lay.nu) if finite[lay.u_index(k) + i]] for k in range(lay.N)] + [[]]
    return idxbx, idxbu


def _blasfeo_mode(tun) -> str:
    """controller.toml [build] blasfeo, overridden by $HIL_BLASFEO (e.g. 'wheel' inside an emulator,
    where TCG runs the AVX2 kernels far slower than the generic ones)."""
    return os.environ.get("HIL_BLASFEO") or str(tun.build.get("blasfeo", "auto"))


def compile_c(c_file: Path, so_file: Path, tuned_blasfeo: Path | None = None) -> list:
    """Compile the solver; with `tuned_blasfeo`, link it and a copy of the wheel's HPIPM staged
    next to the .so (rpath $ORIGIN), else the casadi wheel's libraries in place."""
    tun = calibration.load_tuning()
    cdir = casadi_dir()
    if tuned_blasfeo is not None:
        blasfeo.stage(tuned_blasfeo, cdir, so_file.parent)
        libs = [f"-L{so_file.parent}", "-Wl,-rpath,$ORIGIN"]
    else:
        libs = [f"-L{cdir}", f"-Wl,-rpath,{cdir}"]
    cmd = [tun.build["cc"], *tun.build["cflags"], f"-I{cdir / 'include'}", str(c_file), "-o", str(so_file),
           *libs, "-lhpipm", "-lblasfeo", "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"compiling {c_file} failed ({' '.join(cmd)}):\n{r.stderr[-4000:]}")
    return cmd


def build(controller: str, progress: bool = True, force: bool = False) -> Path:
    """Build (or find in the cache) the solver library of `controller`; returns the .so path."""
    lay = L.layout(controller)
    final = artifact_dir(controller)
    so = final / f"lib{LIB_NAME}.so"
    if so.exists() and not force:
        return so
    root = cache_root()
    root.mkdir(parents=True, exist_ok=True)
    with open(root / f".{controller}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if so.exists() and not force:
            return so  # somebody else built it while we waited
        t0 = time.monotonic()
        tmp = Path(tempfile.mkdtemp(prefix=f".{controller}-", dir=root))
        try:
            _say(progress, f"[ecu build {controller}] 1/3 generating C with CasADi "
                           f"(N={lay.N}, nx={lay.nx}, nu={lay.nu}) ...")
            c_file = _generate_in_child(controller, tmp)
            _say(progress, f"[ecu build {controller}]     {c_file.stat().st_size / 1e6:.1f} MB of C, "
                           f"{time.monotonic() - t0:.1f} s")
            _say(progress, f"[ecu build {controller}] 2/3 compiling with {calibration.load_tuning().build['cc']} "
                           "(tens of seconds) ...")
            tuned, blas_note = None, "the casadi wheel's generic BLASFEO ([build] blasfeo = 'wheel')"
            if blasfeo.wanted(_blasfeo_mode(calibration.load_tuning())):
                tuned, blas_note = blasfeo.tuned_library(root, casadi_dir(), lambda m: _say(progress, f"[ecu build {controller}]     {m}"))
            _say(progress, f"[ecu build {controller}]     linear algebra: {blas_note}")
            t1 = time.monotonic()
            cmd = compile_c(c_file, tmp / so.name, tuned)
            _say(progress, f"[ecu build {controller}]     compiled in {time.monotonic() - t1:.1f} s")
            meta = dict(controller=controller, key=cache_key(controller), nx=lay.nx, nu=lay.nu, nw=lay.nw,
                        ng=lay.ng, np=lay.np, N=lay.N, casadi=importlib.metadata.version("casadi"),
                        patch=PATCH_VERSION, compile=cmd, blasfeo=blas_note, built_unix=time.time())
            (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
            if final.exists():
                shutil.rmtree(final)
            os.replace(tmp, final)
            _say(progress, f"[ecu build {controller}] 3/3 cached at {final} ({time.monotonic() - t0:.1f} s total)")
            removed = prune(controller)
            if removed:
                _say(progress, f"[ecu build {controller}]     removed {len(removed)} older build(s) of {controller} "
                               f"(the cache keeps the newest {KEEP_BUILDS})")
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return so
