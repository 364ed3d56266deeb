"""ctypes bindings of a generated solver library (ecu.codegen): its three functions, each bound
once to preallocated numpy buffers, so a call is one foreign call with no allocation and no
argument conversion (ctypes releases the GIL for it).

    prep(w, p)  -> h, grad, a, lba, uba, lbx, ubx, f   preparation phase of an RTI step
    qp(h, grad, a, lba, uba, lbx, ubx) -> dw, cost, lam_a, lam_x   feedback phase (HPIPM)
    cost_gradient(w, p) -> grad                         the feedback's gradient for a newer p
    online(m)   -> x0, p                                x_0 and p from a snapshot (ecu.online)

The prep outputs are the qp inputs (the same buffers). A null output pointer is not written
(CasADi's calling convention); inputs are always real buffers.
"""

from __future__ import annotations

import ctypes
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ecu import layout as L
from ecu.codegen_feedback import ONLINE_FAILED
from ecu.online import N_MEAS

_DP = ctypes.POINTER(ctypes.c_double)
_LLP = ctypes.POINTER(ctypes.c_longlong)


def _nnz(sp) -> int:
    """Nonzeros of a CasADi compressed sparsity [nrow, ncol, colind..., row...]; [nrow, ncol, 1]
    is CasADi's shorthand for dense (a real colind starts at 0)."""
    nrow, ncol = sp[0], sp[1]
    if ncol == 0:
        return 0
    return nrow * ncol if sp[2] == 1 else sp[2 + ncol]


class _Call(ctypes.Structure):
    """struct hil_call of ecu/codegen_feedback.py: a CFunction's buffers, for a call from C."""
    _fields_ = [("arg", ctypes.c_void_p), ("res", ctypes.c_void_p), ("arg0", ctypes.c_void_p), ("res0", ctypes.c_void_p),
                ("arg_bytes", ctypes.c_longlong), ("res_bytes", ctypes.c_longlong), ("iw", ctypes.c_void_p),
                ("w", ctypes.c_void_p), ("mem", ctypes.c_longlong)]


class CFunction:
    """One generated function `name(arg, res, iw, w, mem)` bound to fixed buffers."""

    def __init__(self, lib, name: str, inputs: list, outputs: list):
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_void_p), _LLP, _DP, ctypes.c_int]
        work = getattr(lib, name + "_work")
        work.argtypes = [_LLP] * 4
        sizes = [ctypes.c_longlong() for _ in range(4)]
        if work(*[ctypes.byref(s) for s in sizes]):
            raise RuntimeError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        n_in, n_out = getattr(lib, name + "_n_in")(), getattr(lib, name + "_n_out")()
        if (n_in, n_out) != (len(inputs), len(outputs)):
            raise RuntimeError(f"{name}: {n_in} inputs / {n_out} outputs, bound {len(inputs)} / {len(outputs)}")
        for kind, bufs in (("in", inputs), ("out", outputs)):
            sparsity = getattr(lib, f"{name}_sparsity_{kind}")
            sparsity.restype = _LLP
            for i, buf in enumerate(bufs):
                nnz = _nnz(sparsity(i))
                if buf is not None and len(buf) != nnz:
                    raise RuntimeError(f"{name}: {kind}put {i} has {nnz} nonzeros, buffer {len(buf)}")
        getattr(lib, name + "_incref")()
        checkout = getattr(lib, name + "_checkout")
        checkout.restype = ctypes.c_int
        mem = checkout()
        if mem < 0:
            raise RuntimeError(f"{name}: no free memory slot (library loaded twice in one process?)")
        self._keep = (inputs, outputs)
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        arg_t = ctypes.c_void_p * max(n_arg, len(inputs))
        res_t = ctypes.c_void_p * max(n_res, len(outputs))
        # the generated code uses the slots of arg and res past its own inputs and outputs as
        # scratch, and overwrote our output pointers with its block pointers (the second call
        # then wrote the step elsewhere): both arrays are restored from these before each call
        self._arg0 = arg_t(*[b.ctypes.data if b is not None else None for b in inputs])
        self._res0 = res_t(*[b.ctypes.data if b is not None else None for b in outputs])
        arg, res = arg_t(), res_t()
        self._restore = ((arg, self._arg0, ctypes.sizeof(arg_t)), (res, self._res0, ctypes.sizeof(res_t)))
        self._args = (arg, res, self._iw.ctypes.data_as(_LLP), self._w.ctypes.data_as(_DP), mem)
        self._fn = fn
        self.name = name

    def __call__(self) -> int:
        for dst, src, size in self._restore:
            ctypes.memmove(dst, src, size)
        return self._fn(*self._args)

    def call_struct(self) -> _Call:
        """This function's buffers as C's struct hil_call (the restore of arg and res included)."""
        (arg, arg0, arg_bytes), (res, res0, res_bytes) = self._restore
        return _Call(ctypes.addressof(arg), ctypes.addressof(res), ctypes.addressof(arg0), ctypes.addressof(res0),
                     arg_bytes, res_bytes, self._iw.ctypes.data, self._w.ctypes.data, self._args[4])


class SolverLibrary:
    """A loaded solver library with the buffers of one controller's problem.

    w0 is the linearisation point; after finish() x is the new iterate w0 + dw, and lbx/ubx
    are the NLP's variable bounds with x_0 pinned (what an NLP solver would be given).
    """

    _loaded: set = set()   # libraries already holding their memory slots in this process

    def __init__(self, so_path: Path, lay: L.Layout):
        self.lib = lib = self._dlopen(Path(so_path))
        nw, ng = lay.nw, lay.ng
        sp_out = lib.prep_sparsity_out
        sp_out.restype = _LLP
        nnz = [_nnz(sp_out(i)) for i in (0, 2)]
        self.w0, self.p = np.zeros(nw), np.zeros(lay.np)
        self.h, self.grad, self.a = np.zeros(nnz[0]), np.zeros(nw), np.zeros(nnz[1])
        self.lba, self.uba, self.dlbx, self.dubx, self.f = np.zeros(ng), np.zeros(ng), np.zeros(nw), np.zeros(nw), np.zeros(1)
        self.dw, self.cost, self.lam_a, self.lam_x = np.zeros(nw), np.zeros(1), np.zeros(ng), np.zeros(nw)
        self.meas, self.x0 = np.zeros(N_MEAS), np.zeros(lay.nx)
        self.x, self.lam_g = np.zeros(nw), self.lam_a
        self.lbx, self.ubx = lay.w_bounds()
        self.lbg, self.ubg = lay.g_bounds()
        self.prep = CFunction(lib, "prep", [self.w0, self.p], [self.h, self.grad, self.a, self.lba, self.uba,
                                                               self.dlbx, self.dubx, self.f])
        # the QP's initial guesses stay zero (HPIPM warm_start 0 initialises itself), but they must be
        # real buffers: the generated QP reads them without a null check
        self._qp_zeros = (np.zeros(nw), np.zeros(nw), np.zeros(ng))
        self.qp = CFunction(lib, "qp", [self.h, self.grad, self.a, self.lba, self.uba, self.dlbx, self.dubx,
                                        *self._qp_zeros, None, None], [self.dw, self.cost, self.lam_a, self.lam_x])
        self.p_tick = np.zeros(lay.np)
        self.online = CFunction(lib, "online", [self.meas], [self.x0, self.p])            # the preparation's x_0 and p
        self.online_tick = CFunction(lib, "online", [self.meas], [self.x0, self.p_tick])  # the feedback's
        self.online_x0 = CFunction(lib, "online_x0", [self.meas], [self.x0])   # ... on the preparation's snapshot
        self.cost_gradient = CFunction(lib, "cost_gradient", [self.w0, self.p_tick], [self.grad])
        lib.hil_qp_stats.argtypes = [_LLP]
        self._stats = (ctypes.c_longlong * 2)()
        lib.hil_qp_set_tol.argtypes = [ctypes.c_double, ctypes.c_int]
        lib.hil_qp_phase_times.argtypes = [_DP]
        self.qp_phase_ms = np.zeros(3)        # the last QP: conversion in, IPM, conversion out [ms]
        lib.hil_qp_set_direct.argtypes = [ctypes.c_int]
        self._prep_call = self.prep.call_struct()
        lib.hil_prep.argtypes = [ctypes.c_void_p]
        self._prep_arg = ctypes.addressof(self._prep_call)
        self._feedback_calls = (self.online_x0.call_struct(), self.qp.call_struct())
        lib.hil_feedback_x0.argtypes = [ctypes.c_void_p] * 6 + [ctypes.c_longlong, ctypes.c_void_p]
        self._feedback_args = (*(ctypes.addressof(c) for c in self._feedback_calls), self.x0.ctypes.data,
                               self.w0.ctypes.data, self.dlbx.ctypes.data, self.dubx.ctypes.data, lay.nx,
                               ctypes.addressof(self._stats))

    def read_qp_phase_times(self) -> np.ndarray:
        """The last QP's own clock (ecu/codegen_patch.py patch 10) into qp_phase_ms."""
        self.lib.hil_qp_phase_times(self.qp_phase_ms.ctypes.data_as(_DP))
        return self.qp_phase_ms

    def direct_fill_state(self) -> int:
        """The QP data conversion (ecu/codegen_direct.py): 2 the direct fill in use, 0 / 1 not yet
        mapped / checked (the first two QPs), -1 refused (the original conversion stays)."""
        return int(self.lib.hil_qp_direct_state())

    def set_direct_fill(self, on: bool) -> None:
        """Tests and A/B runs: off, the QPs convert their data the original way (bit-identical)."""
        self.lib.hil_qp_set_direct(int(bool(on)))

    def set_qp_tolerance(self, tol: float = 0.0, iter_max: int = 0) -> None:
        """Tests only: HPIPM's four residual tolerances and iteration cap for the following QPs
        (ecu/codegen_patch.py patch 8); tol 0 restores the configured ones."""
        self.lib.hil_qp_set_tol(float(tol), int(iter_max))

    @classmethod
    def _dlopen(cls, so_path: Path):
        """The generated code has one memory slot per loaded library (CASADI_MAX_NUM_THREADS
        1, and the HPIPM memory is file-scope): a second controller of the same kind in one
        process loads a private copy."""
        key = str(so_path.resolve())
        if key not in cls._loaded:
            cls._loaded.add(key)
            return ctypes.CDLL(key)
        with tempfile.NamedTemporaryFile(suffix=".so", prefix="hil-solver-", delete=False) as f:
            f.write(so_path.read_bytes())
        try:
            return ctypes.CDLL(f.name)
        finally:
            os.unlink(f.name)   # the mapping stays valid after unlinking

    def run_prep(self) -> tuple[int, float]:
        """prep in one C call (ecu/codegen_feedback.py) -> (return code, wall time [s])."""
        t0 = time.perf_counter()
        rc = self.lib.hil_prep(self._prep_arg)
        return rc, time.perf_counter() - t0

    def pin_x0(self) -> None:
        """The step's first block pinned to the measured x_0: x0 - w0[:nx] as both of its bounds."""
        nx = self.x0.size
        np.subtract(self.x0, self.w0[:nx], out=self.dlbx[:nx])
        self.dubx[:nx] = self.dlbx[:nx]

    def run_feedback_x0(self) -> tuple[int, int, int, float]:
        """online_x0 on meas, pin_x0 and the QP in one C call (ecu/codegen_feedback.py) -> (qp's
        return code, HPIPM status, IPM iterations, wall time [s])."""
        t0 = time.perf_counter()
        rc = self.lib.hil_feedback_x0(*self._feedback_args)
        dt = time.perf_counter() - t0
        if rc == ONLINE_FAILED:
            raise RuntimeError("online_x0() failed")
        return rc, int(self._stats[0]), int(self._stats[1]), dt      # the call wrote the QP's stats

    def run_qp(self) -> tuple[int, int, int, float]:
        """-> (return code, HPIPM status, IPM iterations, wall time [s])."""
        t0 = time.perf_counter()
        rc = self.qp()
        dt = time.perf_counter() - t0
        self.lib.hil_qp_stats(self._stats)
        return rc, int(self._stats[0]), int(self._stats[1]), dt
