"""The NMPC controllers at run time: the generated C solver called through ctypes.

    ctrl = Controller.load("planar", build_if_missing=True, progress=True)
    res = ctrl.solve(state, scenario)      # SolveResult
    angle_rad, torques_nm = ctrl.command(steps_ahead=1)

No CasADi here unless a build is needed (Controller.load -> ecu.codegen.build). Buffers
are preallocated numpy arrays whose addresses are handed to C once; ctypes releases the
GIL for the call. A solve whose QP did not converge or whose plan is not finite is never
used: the last feasible plan stays, and `command(steps_ahead=1+j)` walks along it.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbc import limits
from dbc.contract import ScenarioInfo, VehicleState
from ecu import calibration, codegen, layout as L, online
from ecu.layout import CONTROLLERS

__all__ = ["Controller", "SolveResult", "CONTROLLERS", "STATUS_TEXT"]

# status codes of SolveResult.status: 0..3 are HPIPM's own (hpipm_status), the rest ours
STATUS_TEXT = {0: "success", 1: "QP max iterations", 2: "QP min step", 3: "QP NaN",
               10: "solver returned an error", 11: "non-finite plan"}

_DP = ctypes.POINTER(ctypes.c_double)
# a straight run, no lead, no pre-braking: for warm-up solves and for x_0 alone (it reads no scenario)
_NEUTRAL_SCENARIO = ScenarioInfo(scenario_id=0, set_id=0, speed_set_mps=20.0, mu_nominal=0.9, wind_speed_mps=0.0,
                                 c2_mps2=0.0, ref_amplitude_m=0.0, ref_slope_per_m=0.1, ref_inflection_x_m=500.0,
                                 trigger_x_m=0.0, lead_rear_x_m=0.0, lead_center_y_m=0.0, lead_length_m=0.0,
                                 lead_width_m=0.0, prebrake_decel_mps2=0.0, prebrake_start_x_m=0.0, duration_s=0.0)


@dataclass
class SolveResult:
    ok: bool                  # feasible and finite: this plan is now the one commands come from
    status: int               # STATUS_TEXT
    iterations: int           # SQP iterations
    qp_iterations: int        # HPIPM IPM iterations, summed over the SQP iterations
    cost: float               # objective at the last linearisation point
    solve_time_s: float       # wall time of the C call(s)
    plan_x: np.ndarray        # (N+1, nx) predicted states, ecu.layout order (brake torques in N m)
    plan_u: np.ndarray        # (N, nc) predicted controls (rates; brake rates in N m/s), slacks excluded
    plan_slack: np.ndarray    # (N, n_slack) soft-constraint slacks (fraction of the limit)

    @property
    def max_slack(self) -> float:
        return float(np.max(self.plan_slack)) if self.plan_slack.size else 0.0


def check_finite(obj, name: str):
    """ValueError naming the first NaN/inf field of a contract dataclass."""
    total = 0.0          # fast path, every cycle: a NaN or inf anywhere makes the sum non-finite
    for v in obj.__dict__.values():
        total += sum(v) if isinstance(v, tuple) else v
    if math.isfinite(total):
        return
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        vals = v if isinstance(v, (tuple, list)) else (v,)
        for i, e in enumerate(vals):
            if isinstance(e, (int, float)) and not isinstance(e, bool) and not math.isfinite(e):
                idx = f"[{i}]" if isinstance(v, (tuple, list)) else ""
                raise ValueError(f"{name}.{f.name}{idx} is not finite ({e!r}); refusing to solve")


class _CSolver:
    """The generated function `solver(arg, res, iw, w, mem)` with preallocated buffers."""

    _loaded: set = set()   # libraries already holding their one memory slot in this process

    def __init__(self, so_path: Path, lay: L.Layout):
        self.lib = self._dlopen(Path(so_path))
        lib = self.lib
        lib.solver.restype = ctypes.c_int
        lib.solver.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_void_p),
                               ctypes.POINTER(ctypes.c_longlong), _DP, ctypes.c_int]
        lib.solver_work.argtypes = [ctypes.POINTER(ctypes.c_longlong)] * 4
        lib.solver_checkout.restype = ctypes.c_int
        lib.hil_solver_stats.argtypes = [ctypes.POINTER(ctypes.c_longlong)]
        lib.hil_set_max_iter.argtypes = [ctypes.c_longlong]
        if lib.solver_casadi_int_size() != 8:
            raise RuntimeError("generated code uses a casadi_int that is not 64 bit")
        sz = [ctypes.c_longlong() for _ in range(4)]
        if lib.solver_work(*[ctypes.byref(s) for s in sz]):
            raise RuntimeError("solver_work failed")
        n_arg, n_res, n_iw, n_w = (s.value for s in sz)
        lib.solver_incref()
        self.mem = lib.solver_checkout()
        if self.mem < 0:
            raise RuntimeError(f"{so_path}: no free solver memory (library loaded twice in one process?)")
        nw, ng, np_ = lay.nw, lay.ng, lay.np
        self.x0, self.p = np.zeros(nw), np.zeros(np_)
        self.lbx, self.ubx = np.zeros(nw), np.zeros(nw)
        self.lbg, self.ubg = np.zeros(ng), np.zeros(ng)
        self.lam_x0, self.lam_g0 = np.zeros(nw), np.zeros(ng)
        self.x, self.f, self.g = np.zeros(nw), np.zeros(1), np.zeros(ng)
        self.lam_x, self.lam_g = np.zeros(nw), np.zeros(ng)
        self.iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self.w = np.zeros(max(n_w, 1))
        self.arg = (ctypes.c_void_p * max(n_arg, 8))()
        self.res = (ctypes.c_void_p * max(n_res, 6))()
        for i, a in enumerate((self.x0, self.p, self.lbx, self.ubx, self.lbg, self.ubg, self.lam_x0, self.lam_g0)):
            self.arg[i] = a.ctypes.data
        for i, a in enumerate((self.x, self.f, self.g, self.lam_x, self.lam_g)):
            self.res[i] = a.ctypes.data
        self.res[5] = None  # lam_p not wanted
        self._iw_p = self.iw.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong))
        self._w_p = self.w.ctypes.data_as(_DP)
        self._stats = (ctypes.c_longlong * 4)()
        for i in range(lib.solver_n_in()):
            sp = lib.solver_sparsity_in
            sp.restype = ctypes.POINTER(ctypes.c_longlong)
            s = sp(i)
            if s[0] != (nw, np_, nw, nw, ng, ng, nw, ng)[i] or s[1] != 1:
                raise RuntimeError(f"{so_path}: input {i} has shape {s[0]}x{s[1]}, layout says otherwise")

    @classmethod
    def _dlopen(cls, so_path: Path):
        """The generated code has one memory slot per loaded library (CASADI_MAX_NUM_THREADS
        1): a second controller of the same kind in one process loads a private copy."""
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

    def set_max_iter(self, n: int):
        self.lib.hil_set_max_iter(int(n))

    def __call__(self):
        """-> (return code, qp status, qp iterations, sqp iterations, wall time [s])."""
        t0 = time.perf_counter()
        rc = self.lib.solver(self.arg, self.res, self._iw_p, self._w_p, self.mem)
        dt = time.perf_counter() - t0
        self.lib.hil_solver_stats(self._stats)
        return rc, int(self._stats[0]), int(self._stats[1]), int(self._stats[2]), dt


class _COnline:
    """The generated `online(m) -> (x0, p)` (ecu.online) bound to fixed buffers: one ctypes call."""

    def __init__(self, lib, meas: np.ndarray, x0: np.ndarray, p: np.ndarray):
        fn = lib.online
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_void_p),
                       ctypes.POINTER(ctypes.c_longlong), _DP, ctypes.c_int]
        sz = [ctypes.c_longlong() for _ in range(4)]
        lib.online_work.argtypes = [ctypes.POINTER(ctypes.c_longlong)] * 4
        if lib.online_work(*[ctypes.byref(v) for v in sz]):
            raise RuntimeError("online_work failed")
        n_arg, n_res, n_iw, n_w = (v.value for v in sz)
        self._keep = (meas, x0, p)
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        self._arg = (ctypes.c_void_p * max(n_arg, 1))(meas.ctypes.data)
        self._res = (ctypes.c_void_p * max(n_res, 2))(x0.ctypes.data, p.ctypes.data)
        self._args = (self._arg, self._res, self._iw.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong)),
                      self._w.ctypes.data_as(_DP), 0)
        self._fn = fn

    def __call__(self) -> None:
        if self._fn(*self._args):
            raise RuntimeError("online() failed")


class Controller:
    """One NMPC (planar, nl-bicycle or lin-bicycle) with its warm start and last feasible plan."""

    def __init__(self, name: str, so_path: Path):
        self.name = name
        self.layout = L.layout(name)
        self.vehicle = calibration.load_vehicle()
        self.tuning = calibration.load_tuning()
        self.so_path = Path(so_path)
        self._c = _CSolver(self.so_path, self.layout)
        lay = self.layout
        self._lbw, self._ubw = lay.w_bounds()
        self._lbg, self._ubg = lay.g_bounds()
        self._c.lbg[:] = self._lbg
        self._c.ubg[:] = self._ubg
        self._meas = np.zeros(online.N_MEAS)
        self._x0 = np.zeros(lay.nx)
        self._online = _COnline(self._c.lib, self._meas, self._x0, self._c.p)
        self._second_below_s = float(self.tuning.solver.get("second_iteration_below_s", 0.0))
        self._vx_weight = online.prebrake_speed_weight(name, self.tuning)
        self.reset()

    # --- construction -------------------------------------------------------------------
    @classmethod
    def load(cls, name: str, build_if_missing: bool = True, progress: bool = True) -> "Controller":
        so = codegen.library_path(name)
        if not so.exists():
            if not build_if_missing:
                raise FileNotFoundError(f"no solver built for {name!r} at {so}; run `python -m ecu.codegen {name}`")
            so = codegen.build(name, progress=progress)
        return cls(name, so)

    def meta(self) -> dict:
        return json.loads((self.so_path.parent / "meta.json").read_text())

    # --- state ----------------------------------------------------------------------------
    def note_issued(self, brake_torque_nm) -> None:
        """The brake torques that actually went out last cycle (a fallback step or a FAULT ramp
        included): they are the Tb_cal memory the next solve starts from."""
        if self.layout.has_brakes:
            self._issued_tb = np.clip(np.asarray(brake_torque_nm, float), 0.0, limits.BRAKE_TORQUE_MAX_NM)

    def prepare(self) -> None:
        """Before the tick: write the shifted warm start and the horizon bounds into the solver's
        input buffers. None of it depends on the coming snapshot (only x_0 does, and solve()
        writes that), so it is work taken off the path from the tick to the command."""
        c = self._c
        w0, lx0, lg0 = self._initial_guess(None)
        c.x0[:] = w0
        c.lam_x0[:] = lx0
        c.lam_g0[:] = lg0
        c.lbx[:] = self._lbw
        c.ubx[:] = self._ubw
        self._prepared = self._warm is not None     # a cold start needs x_0 for its guess

    def prefetch(self) -> None:
        """prepare(), then run the C solver once on the previous cycle's data and throw the
        result away: between two 35 ms ticks other processes evict the solver's code and data
        from the caches, which made a solve in the ECU twice as slow as back to back. The
        next solve() overwrites x_0 and p, and every output buffer."""
        if self._warm is None or self._last_inputs is None:
            return
        self.prepare()
        c = self._c
        x0 = self._load_inputs(*self._last_inputs)     # the path of solve(), for its caches too
        c.x0[:self.layout.nx] = x0
        c.lbx[:self.layout.nx] = x0
        c.ubx[:self.layout.nx] = x0
        c()

    def warm_up(self, solves: int = 3) -> float:
        """Solve a straight run a few times and forget it: the first solves of a fresh library
        are slow (cold code, first-touch memory), and an ECU does that before its first cycle,
        not inside it. Returns the slowest warm-up solve time [s]."""
        speed = 20.0
        state = VehicleState(plant_step=0, sim_time_s=0.0, vx_mps=speed, vy_mps=0.0, yaw_rate_radps=0.0, yaw_rad=0.0,
                             x_m=0.0, y_m=0.0, road_wheel_angle_rad=0.0, brake_torque_nm=(0.0,) * 4,
                             wheel_speed_radps=(speed / self.vehicle.wheel_radius_m,) * 4, ax_mps2=0.0, ay_mps2=0.0,
                             drive_torque_nm=0.0)
        scenario = dataclasses.replace(_NEUTRAL_SCENARIO, speed_set_mps=speed)
        slowest = max(self.solve(state, scenario).solve_time_s for _ in range(solves))
        self.reset()
        return slowest

    def reset(self):
        """Forget the warm start, the last feasible plan and the issued command."""
        self._warm = None            # (w, lam_x, lam_g) of the last solve used for warm start
        self._prepared = False       # prepare() has written the warm start for the next solve
        self._last_inputs = None     # (state, scenario) of the last solve, for prefetch()
        self._plan_x = None
        self._plan_u = None
        self._issued_tb = None       # brake torques of the last command issued (Tb_cal memory)
        self.plan_age = 0            # solves since the last feasible plan

    @property
    def has_plan(self) -> bool:
        return self._plan_x is not None

    # --- problem data ------------------------------------------------------------------
    # x_0 and p come from ecu.online; the runtime path uses its generated C (_load_inputs),
    # these numpy twins serve tests and tools
    def measured_x0(self, st: VehicleState) -> np.ndarray:
        return self.online_data_numpy(st, None)[0]

    def parameters(self, st: VehicleState, sc: ScenarioInfo, out: np.ndarray | None = None) -> np.ndarray:
        p = self.online_data_numpy(st, sc)[1]
        if out is not None:
            out[:] = p
            return out
        return p

    def online_data_numpy(self, st: VehicleState, sc: ScenarioInfo | None):
        sc = sc if sc is not None else _NEUTRAL_SCENARIO
        return online.online_data(self.name, self.vehicle, self._vx_weight,
                                  online.measurement(st, sc, self._issued_tb), xp=np)

    def _load_inputs(self, state: VehicleState, scenario: ScenarioInfo) -> np.ndarray:
        """The generated `online` function writes x_0 (returned) and p (into the solver's
        parameter buffer) from the snapshot; refuses non-finite inputs before any C runs."""
        m = online.measurement(state, scenario, self._issued_tb, out=self._meas)
        if not math.isfinite(m.sum()):          # one test each cycle; the field is named on failure only
            check_finite(state, "state")
            check_finite(scenario, "scenario")
            raise ValueError("non-finite input; refusing to solve")
        self._online()
        return self._x0

    def _initial_guess(self, x0: np.ndarray | None):
        lay = self.layout
        if self._warm is None:
            if x0 is None:
                return np.zeros(lay.nw), np.zeros(lay.nw), np.zeros(lay.ng)
            X = np.tile(x0, (lay.N + 1, 1))
            k = np.arange(lay.N + 1)
            X[:, 4] = x0[4] + x0[0] * L.TS * k * math.cos(x0[3])
            X[:, 5] = x0[5] + x0[0] * L.TS * k * math.sin(x0[3])
            U = np.zeros((lay.N, lay.nu))
            return lay.join(X, U), np.zeros(lay.nw), np.zeros(lay.ng)
        w, lam_x, lam_g = self._warm
        X, U = lay.split(w)
        Xs = np.vstack([X[1:], X[-1:]])
        Us = np.vstack([U[1:], U[-1:]])
        Us[0, lay.nc:] = 0.0
        if x0 is not None:                    # None: prepare(), solve() writes x_0 later
            Xs[0] = x0
        lX, lU = lay.split(lam_x)
        lam_xs = lay.join(np.vstack([lX[1:], lX[-1:]]), np.vstack([lU[1:], lU[-1:]]))
        # g = [gap_0, (gap_k, path_k) for k = 1..N-1]: block i belongs to stage i+1
        nx, npth = lay.nx, lay.npath
        blocks = lam_g[nx:].reshape(lay.N - 1, nx + npth)
        lam_gs = np.empty_like(lam_g)
        lam_gs[:nx] = blocks[0, :nx]
        new_blocks = lam_gs[nx:].reshape(lay.N - 1, nx + npth)
        new_blocks[:-1] = blocks[1:]
        new_blocks[-1] = blocks[-1]
        return lay.join(Xs, Us), lam_xs, lam_gs

    # --- solving --------------------------------------------------------------------------
    def solve(self, state: VehicleState, scenario: ScenarioInfo) -> SolveResult:
        return self.finish(self.solve_c(state, scenario))

    def solve_c(self, state: VehicleState, scenario: ScenarioInfo) -> tuple:
        """The part of solve() up to the C call's return: (rc, qp status, qp iterations, SQP
        iterations, wall time). first_command() reads the command straight from the output
        buffer, so it can go out before finish() builds the plan and the warm start."""
        lay, c = self.layout, self._c
        x0 = self._load_inputs(state, scenario)
        self._last_inputs = (state, scenario)
        if self._prepared:
            c.x0[:lay.nx] = x0
        else:
            w0, lx0, lg0 = self._initial_guess(x0)
            c.x0[:] = w0
            c.lam_x0[:] = lx0
            c.lam_g0[:] = lg0
            c.lbx[:] = self._lbw
            c.ubx[:] = self._ubw
        self._prepared = False
        c.lbx[:lay.nx] = x0
        c.ubx[:lay.nx] = x0
        rc, qp_status, qp_iter, sqp_iter, dt = c()
        if rc == 0 and qp_status == 0 and self._second_below_s > 0.0 and dt < self._second_below_s:
            c.x0[:] = c.x
            c.lam_x0[:] = c.lam_x
            c.lam_g0[:] = c.lam_g
            rc2, qs2, qi2, si2, dt2 = c()
            rc, qp_status, qp_iter, sqp_iter, dt = rc2, qs2, qp_iter + qi2, sqp_iter + si2, dt + dt2
        return rc, qp_status, qp_iter, sqp_iter, dt

    def first_command(self, raw: tuple):
        """(road_wheel_angle_cmd_rad, brake torques [N m] array) of step 1 of the solve solve_c()
        just returned, or None when that solve is not usable (the same test as finish())."""
        rc, qp_status = raw[0], raw[1]
        c, lay = self._c, self.layout
        if rc != 0 or qp_status != 0 or not (np.isfinite(c.x).all() and math.isfinite(c.f[0])):
            return None
        i = lay.x_index(1)
        angle = min(max(float(c.x[i + 6]), -limits.ROAD_WHEEL_ANGLE_MAX_RAD), limits.ROAD_WHEEL_ANGLE_MAX_RAD)
        if not lay.has_brakes:
            return angle, np.zeros(4)
        return angle, np.clip(c.x[i + 11:i + 15] * L.TORQUE_SCALE_NM, 0.0, limits.BRAKE_TORQUE_MAX_NM)

    def finish(self, raw: tuple) -> SolveResult:
        """The SolveResult of the solve solve_c() returned; keeps the plan and the warm start."""
        return self._finish(*raw)

    def _finish(self, rc, qp_status, qp_iter, sqp_iter, dt) -> SolveResult:
        lay, c = self.layout, self._c
        finite = bool(np.all(np.isfinite(c.x)) and np.isfinite(c.f[0]))
        status = 10 if rc != 0 else (qp_status if qp_status != 0 else (0 if finite else 11))
        if status == 0 and not finite:
            status = 11
        ok = status == 0
        X, U = lay.split(c.x.copy())
        if ok:
            self._plan_x, self._plan_u = X, U
            self._warm = (c.x.copy(), c.lam_x.copy(), c.lam_g.copy())
            self.plan_age = 0
        else:
            self.plan_age += 1
            if self._plan_x is not None:
                # warm start the next solve from the last feasible plan, shifted to now
                w = lay.join(self._plan_x, self._plan_u)
                for _ in range(self.plan_age - 1):
                    Xp, Up = lay.split(w)
                    w = lay.join(np.vstack([Xp[1:], Xp[-1:]]), np.vstack([Up[1:], Up[-1:]]))
                self._warm = (w, np.zeros(lay.nw), np.zeros(lay.ng))
            else:
                self._warm = None
        Xo, Uo = X.copy(), U[:, :lay.nc].copy()
        if lay.has_brakes:
            Xo[:, 7:15] *= L.TORQUE_SCALE_NM
            Uo[:, 1:5] *= L.TORQUE_SCALE_NM
        return SolveResult(ok=ok, status=int(status), iterations=int(sqp_iter), qp_iterations=int(qp_iter),
                           cost=float(c.f[0]), solve_time_s=dt, plan_x=Xo, plan_u=Uo,
                           plan_slack=U[:, lay.nc:].copy())

    def command(self, steps_ahead: int = 1):
        """(road_wheel_angle_cmd_rad, (Tb_fl, Tb_fr, Tb_rl, Tb_rr) [N m]) from the last feasible plan.

        steps_ahead=1 is plan state x_1 (the setpoint for the coming cycle); it is clamped
        to 1..N. The torques become the Tb_cal memory of the next solve.
        """
        if self._plan_x is None:
            raise RuntimeError("no feasible plan yet (call solve() first)")
        k = min(max(int(steps_ahead), 1), self.layout.N)
        xk = self._plan_x[k]
        angle = float(np.clip(xk[6], -limits.ROAD_WHEEL_ANGLE_MAX_RAD, limits.ROAD_WHEEL_ANGLE_MAX_RAD))
        if self.layout.has_brakes:
            tb = tuple(float(np.clip(xk[11 + j] * L.TORQUE_SCALE_NM, 0.0, limits.BRAKE_TORQUE_MAX_NM[j]))
                       for j in range(4))
        else:
            tb = (0.0, 0.0, 0.0, 0.0)
        self._issued_tb = np.array(tb) if self.layout.has_brakes else None
        return angle, tb

    # --- for tests and tools ---------------------------------------------------------------
    def iterate_in_place(self, n_iter: int) -> SolveResult:
        """Re-run the solver from its own last output (no shift) with an SQP cap of n_iter."""
        c = self._c
        c.x0[:] = c.x
        c.lam_x0[:] = c.lam_x
        c.lam_g0[:] = c.lam_g
        c.set_max_iter(n_iter)
        try:
            rc, qs, qi, si, dt = c()
        finally:
            c.set_max_iter(int(self.tuning.solver["sqp_max_iter"]))
        return self._finish(rc, qs, qi, si, dt)
