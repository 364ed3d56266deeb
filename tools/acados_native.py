"""The acados solver built by tools/acados_ocp.py, loaded into the bench's own process.

acados' libacados.so needs libhpipm.so and libblasfeo.so under the same sonames as the
project's solver (ecu/csolver.py), but a different HPIPM build. In one linker namespace the
second library asking for a soname gets the first one loaded, whatever its path or
RTLD_LOCAL/RTLD_DEEPBIND: acados would run on the project's HPIPM (another version of its
structs). So acados goes into a namespace of its own (glibc dlmopen, LM_ID_NEWLM): its
libacados, libhpipm, libblasfeo, libm and libc are separate copies there, and no symbol of
either solver binds to the other's.

The namespace's root is a small shim library (built once next to the solver) whose DT_NEEDED
lists the solver, libacados, libhpipm, libblasfeo, libqpOASES_e and libm, with a DT_RPATH
(searched for the dependencies' dependencies too): the namespace's global scope is the
root's dependency tree, which is where the symbols libblasfeo.so takes from libm without
naming it (fminf) are found. dlmopen refuses RTLD_GLOBAL, so that is the only way.
"""

from __future__ import annotations

import ctypes
import os
import subprocess
from pathlib import Path

import numpy as np

LM_ID_NEWLM = -1
RTLD_NOW = 2
RTLD_DI_LMID = 1

_VP, _DP, _CP, _I = ctypes.c_void_p, ctypes.POINTER(ctypes.c_double), ctypes.c_char_p, ctypes.c_int
_libc = ctypes.CDLL(None)
_libc.dlmopen.restype, _libc.dlmopen.argtypes = _VP, [ctypes.c_long, _CP, _I]
_libc.dlsym.restype, _libc.dlsym.argtypes = _VP, [_VP, _CP]
_libc.dlerror.restype = _CP
_libc.dlinfo.argtypes = [_VP, _I, _VP]


class NamespaceError(RuntimeError):
    pass


def shim(build_dir: Path, lib_dir: Path, solver_lib: Path) -> Path:
    """The namespace root (see module docstring), built once per acados build."""
    out = build_dir / "libhil_acados_ns.so"
    if out.exists() and out.stat().st_mtime >= solver_lib.stat().st_mtime:
        return out
    src, tmp = build_dir / f"hil_acados_ns-{os.getpid()}.c", Path(f"{out}.{os.getpid()}")   # two benches may build at once
    src.write_text("/* root of the acados linker namespace (tools/acados_native.py) */\n")
    name = solver_lib.name[3:-3]             # libX.so -> X
    cmd = ["gcc", "-shared", "-fPIC", str(src), "-o", str(tmp), "-Wl,--no-as-needed",
           f"-L{lib_dir}", f"-L{solver_lib.parent}", f"-l{name}", "-lacados", "-lhpipm", "-lblasfeo",
           "-lqpOASES_e", "-lm", f"-Wl,--disable-new-dtags,-rpath,{lib_dir}:{solver_lib.parent}"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    src.unlink(missing_ok=True)
    if r.returncode != 0:
        raise NamespaceError(f"building the acados namespace root failed: {r.stderr.strip()[-300:]}")
    tmp.rename(out)
    return out


def open_namespace(root: Path, solver_lib: Path) -> tuple[int, int]:
    """dlmopen the root into a new namespace; -> (handle of the solver library, namespace id)."""
    h = _libc.dlmopen(LM_ID_NEWLM, str(root).encode(), RTLD_NOW)
    if not h:
        raise NamespaceError(f"dlmopen {root}: {(_libc.dlerror() or b'?').decode()}")
    lmid = ctypes.c_long()
    _libc.dlinfo(h, RTLD_DI_LMID, ctypes.byref(lmid))
    hs = _libc.dlmopen(lmid.value, str(solver_lib).encode(), RTLD_NOW)   # already loaded there: its handle
    if not hs:
        raise NamespaceError(f"dlmopen {solver_lib}: {(_libc.dlerror() or b'?').decode()}")
    return hs, lmid.value


class NativeAcados:
    """The generated acados OCP solver `model` (e.g. hil_planar), driven through acados' C API."""

    def __init__(self, root: Path, solver_lib: Path, model: str, lay, mu0: float | None):
        self.handle, self.lmid = open_namespace(root, solver_lib)
        self.lay = lay

        def fn(name, restype, *argtypes):
            addr = _libc.dlsym(self.handle, name.encode())
            if not addr:
                raise NamespaceError(f"{solver_lib.name} has no symbol {name}")
            return ctypes.CFUNCTYPE(restype, *argtypes)(addr)

        self.capsule = fn(f"{model}_acados_create_capsule", _VP)()
        if fn(f"{model}_acados_create", _I, _VP)(self.capsule):
            raise NamespaceError(f"{model}_acados_create failed")
        get = {k: fn(f"{model}_acados_get_nlp_{k}", _VP, _VP)(self.capsule) for k in ("config", "dims", "in", "out", "solver", "opts")}
        self.config, self.dims, self.nin, self.nout = get["config"], get["dims"], get["in"], get["out"]
        self.nsolver, self.opts = get["solver"], get["opts"]
        self._solve = fn(f"{model}_acados_solve", _I, _VP)
        self._params = fn(f"{model}_acados_update_params", _I, _VP, _I, _DP, _I)
        self._out_set = fn("ocp_nlp_out_set", None, _VP, _VP, _VP, _I, _CP, _VP)
        self._out_get = fn("ocp_nlp_out_get", None, _VP, _VP, _VP, _I, _CP, _VP)
        self._cons_set = fn("ocp_nlp_constraints_model_set", _I, _VP, _VP, _VP, _I, _CP, _VP)
        self._opts_set = fn("ocp_nlp_solver_opts_set", None, _VP, _VP, _CP, _VP)
        self._get = fn("ocp_nlp_get", None, _VP, _VP, _CP, _VP)
        if mu0 is not None:
            self.set_option("qp_mu0", ctypes.c_double(mu0))
        self._phase = {k: ctypes.c_int(k) for k in (1, 2)}

    def set_option(self, field: str, value) -> None:
        self._opts_set(self.config, self.opts, field.encode(), ctypes.byref(value))

    def set_out(self, stage: int, field: bytes, v: np.ndarray) -> None:
        self._out_set(self.config, self.dims, self.nout, stage, field, v.ctypes.data)

    def get_out(self, stage: int, field: bytes, n: int) -> np.ndarray:
        v = np.zeros(n)
        self._out_get(self.config, self.dims, self.nout, stage, field, v.ctypes.data)
        return v

    def set_bounds(self, stage: int, field: bytes, v: np.ndarray) -> None:
        if self._cons_set(self.config, self.dims, self.nin, stage, field, v.ctypes.data):
            raise NamespaceError(f"constraints_model_set {field!r} at stage {stage} failed")

    def set_params(self, stage: int, v: np.ndarray) -> None:
        self._params(self.capsule, stage, v.ctypes.data_as(_DP), len(v))

    def run_phase(self, phase: int) -> int:
        """One RTI phase (1 preparation, 2 feedback): the timed C call."""
        self._opts_set(self.config, self.opts, b"rti_phase", ctypes.byref(self._phase[phase]))
        return self._solve(self.capsule)

    def stat(self, field: str) -> float:
        v = ctypes.c_double()
        self._get(self.config, self.nsolver, field.encode(), ctypes.byref(v))
        return v.value

    def qp_iterations(self) -> int:
        """acados' statistics matrix, row 2 for SQP-RTI (as its Python wrapper reads it)."""
        m, n, it = (ctypes.c_int64() for _ in range(3))
        for field, v in ((b"stat_m", m), (b"stat_n", n), (b"sqp_iter", it)):
            self._get(self.config, self.nsolver, field, ctypes.byref(v))
        stats = np.zeros((n.value + 1, min(m.value, it.value + 1)))
        self._get(self.config, self.nsolver, b"statistics", stats.ctypes.data)
        return int(np.sum(stats[2, :]))
