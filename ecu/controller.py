"""The NMPC controllers at run time: the generated C solver called through ctypes.

    ctrl = Controller.load("planar", build_if_missing=True, progress=True)
    res = ctrl.solve(state, scenario)      # SolveResult: prepare + feedback at once
    angle_rad, torques_nm = ctrl.command(steps_ahead=1)

One SQP real-time iteration per cycle, in its two phases (ecu.ocp.rti_functions):
    ctrl.prepare(state, scenario)          # before the tick: shift the warm start, x_0 and p
                                           # from the latest snapshot, linearise (C `prep`)
    raw = ctrl.solve_c(state, scenario)    # at the tick: x_0 of the tick's snapshot, HPIPM QP (C `qp`)
    ctrl.first_command(raw)                # the command, straight from the QP's step
    res = ctrl.finish(raw)                 # after sending: plan, warm start, SolveResult
With the same snapshot in both phases the step is exactly sqpmethod's; with a newer one at
the tick, x_0 and the cost's reference are the tick's, the dynamics and constraints stay
linearised at the older one (the RTI feedback).

No CasADi here unless a build is needed (Controller.load -> ecu.codegen.build); the C
bindings and their preallocated buffers are in ecu.csolver. A solve whose QP did not
converge or whose plan is not finite is never used: the last feasible plan stays, and
`command(steps_ahead=1+j)` walks along it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dbc import limits
from dbc.contract import ScenarioInfo, VehicleState
from dbc.messages import BusSolverStatus
from ecu import calibration, codegen, online
from ecu import layout as L
from ecu.csolver import SolverLibrary
from ecu.layout import CONTROLLERS

__all__ = ["Controller", "SolveResult", "RawSolve", "SolveStatus", "CONTROLLERS", "STATUS_TEXT"]


class SolveStatus(IntEnum):
    """SolveResult.status: 0..3 are HPIPM's own (hpipm_status), the rest ours."""
    OK = 0
    QP_MAX_ITER = 1
    QP_MIN_STEP = 2
    QP_NAN = 3
    QP_INCONSISTENT_EQ = 4
    SOLVER_ERROR = 10         # a C call returned an error with the QP's status still 0
    NON_FINITE_PLAN = 11      # the QP converged, but its step or cost is not finite

    @classmethod
    def of(cls, rc: int, qp_status: int) -> SolveStatus:
        """The status of a feedback whose C calls returned `rc` and HPIPM `qp_status`."""
        if rc != 0 and qp_status == 0:
            return cls.SOLVER_ERROR
        return cls(qp_status) if qp_status in cls._value2member_map_ else cls.SOLVER_ERROR

    @property
    def bus_status(self) -> BusSolverStatus:
        """The DBC's ECU_STATUS.solver_status for this status (the one place they are mapped)."""
        return _BUS_STATUS[self]


_BUS_STATUS = {SolveStatus.OK: BusSolverStatus.OK, SolveStatus.QP_MAX_ITER: BusSolverStatus.MAX_ITER,
               SolveStatus.QP_MIN_STEP: BusSolverStatus.QP_FAIL, SolveStatus.QP_NAN: BusSolverStatus.NON_FINITE,
               SolveStatus.QP_INCONSISTENT_EQ: BusSolverStatus.QP_FAIL,
               SolveStatus.SOLVER_ERROR: BusSolverStatus.QP_FAIL, SolveStatus.NON_FINITE_PLAN: BusSolverStatus.NON_FINITE}
STATUS_TEXT = {SolveStatus.OK: "success", SolveStatus.QP_MAX_ITER: "QP max iterations", SolveStatus.QP_MIN_STEP: "QP min step",
               SolveStatus.QP_NAN: "QP NaN", SolveStatus.QP_INCONSISTENT_EQ: "QP inconsistent equalities",
               SolveStatus.SOLVER_ERROR: "solver returned an error",
               SolveStatus.NON_FINITE_PLAN: "non-finite plan"}


class RawSolve(NamedTuple):
    """What solve_c() returns: the C calls' codes and times, before finish() builds the plan."""
    rc: int                   # the C functions' return code (0: ran)
    qp_status: int            # HPIPM's status (SolveStatus 0..3)
    qp_iterations: int        # HPIPM IPM iterations
    sqp_iterations: int
    solve_time_s: float       # preparation + feedback
    feedback_time_s: float    # the feedback's C calls: x_0 (and p, gradient), its bounds, the QP

# a straight run, no lead, no pre-braking: for warm-up solves and for x_0 alone (it reads no scenario)
_NEUTRAL_SCENARIO = ScenarioInfo(scenario_id=0, set_id=0, speed_set_mps=20.0, mu_nominal=0.9, wind_speed_mps=0.0,
                                 c2_mps2=0.0, ref_amplitude_m=0.0, ref_slope_per_m=0.1, ref_inflection_x_m=500.0,
                                 trigger_x_m=0.0, lead_rear_x_m=0.0, lead_center_y_m=0.0, lead_length_m=0.0,
                                 lead_width_m=0.0, prebrake_decel_mps2=0.0, prebrake_start_x_m=0.0, duration_s=0.0)


@dataclass
class SolveResult:
    ok: bool                  # feasible and finite: this plan is now the one commands come from
    status: SolveStatus
    iterations: int           # SQP iterations
    qp_iterations: int        # HPIPM IPM iterations, summed over the SQP iterations
    cost: float               # objective at the last linearisation point
    solve_time_s: float       # wall time of the C calls: preparation + feedback
    feedback_time_s: float    # of which the feedback (after the tick: x_0, its bounds, the QP)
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


def _call(fn) -> None:
    """A generated C function (ecu.csolver.CFunction); a non-zero return code raises."""
    if fn():
        raise RuntimeError(f"{fn.name}() failed")


class Controller:
    """One NMPC (planar, nl-bicycle or lin-bicycle) with its warm start and last feasible plan."""

    def __init__(self, name: str, so_path: Path):
        self.name = name
        self.speculation_hits = 0    # feedbacks answered by speculate() (counted over the life of the object)
        self.layout = L.layout(name)
        self.vehicle = calibration.load_vehicle()
        self.tuning = calibration.load_tuning()
        self.so_path = Path(so_path)
        self._c = SolverLibrary(self.so_path, self.layout)
        self._vx_weight = online.prebrake_speed_weight(name, self.tuning)
        self.reset()

    # --- construction -------------------------------------------------------------------
    @classmethod
    def load(cls, name: str, build_if_missing: bool = True, progress: bool = True) -> Controller:
        so = codegen.library_path(name)
        if not so.exists():
            if not build_if_missing:
                raise FileNotFoundError(f"no solver built for {name!r} at {so}; run `ecu build {name}`")
            so = codegen.build(name, progress=progress)
        return cls(name, so)

    # --- state ----------------------------------------------------------------------------
    def note_issued(self, brake_torque_nm) -> None:
        """The brake torques that actually went out last cycle (a fallback step or a FAULT ramp
        included): they are the Tb_cal memory the next solve starts from."""
        if self.layout.has_brakes:
            self._issued_tb = np.clip(np.asarray(brake_torque_nm, float), 0.0, limits.BRAKE_TORQUE_MAX_NM)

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
        self._warm = None            # w of the last solve, the warm start of the next
        self._prepared = False       # prepare() has linearised for the next feedback
        self._prep_time_s = 0.0
        self._grad_inputs = (None, None)   # (state, scenario) whose reference c.grad holds
        self._speculation = None     # (state, scenario, issued brake, raw) of speculate()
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

    def parameters(self, st: VehicleState, sc: ScenarioInfo) -> np.ndarray:
        return self.online_data_numpy(st, sc)[1]

    def online_data_numpy(self, st: VehicleState, sc: ScenarioInfo | None):
        sc = sc if sc is not None else _NEUTRAL_SCENARIO
        return online.online_data(self.name, self.vehicle, self._vx_weight,
                                  online.measurement(st, sc, self._issued_tb), xp=np)

    def _load_measurement(self, state: VehicleState, scenario: ScenarioInfo) -> None:
        """The snapshot into the measurement vector c.meas; non-finite inputs are refused before
        any C runs."""
        m = online.measurement(state, scenario, self._issued_tb, out=self._c.meas)
        if not math.isfinite(m.sum()):          # one test each cycle; the field is named on failure only
            check_finite(state, "state")
            check_finite(scenario, "scenario")
            raise ValueError("non-finite input; refusing to solve")

    def _load_inputs(self, state: VehicleState, scenario: ScenarioInfo, online_fn=None) -> np.ndarray:
        """A generated online function writes x_0 (returned) and p from the snapshot: `online_fn`
        c.online (the default: the preparation's p), c.online_tick (the feedback's own p_tick) or
        c.online_x0 (x_0 alone)."""
        self._load_measurement(state, scenario)
        _call(online_fn or self._c.online)
        return self._c.x0

    def _initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """The last solution shifted by one step, x_0 in front; a straight run at x_0 without one."""
        lay = self.layout
        if self._warm is None:
            X = np.tile(x0, (lay.N + 1, 1))
            k = np.arange(lay.N + 1)
            X[:, L.Y] = x0[L.Y] + x0[L.VX] * L.TS * k * math.sin(x0[L.PSI])
            return lay.join(X, np.zeros((lay.N, lay.nu)))
        X, U = lay.split(self._warm)
        Xs = np.vstack([X[1:], X[-1:]])
        Us = np.vstack([U[1:], U[-1:]])
        Us[0, lay.nc:] = 0.0
        Xs[0] = x0
        return lay.join(Xs, Us)

    # --- the two phases of an RTI step ----------------------------------------------------
    def prepare(self, state: VehicleState, scenario: ScenarioInfo) -> None:
        """Preparation phase (before the tick): x_0 and p from this snapshot, the warm start
        shifted with x_0 in front, and the linearisation there (C `prep`)."""
        c = self._c
        self._prepared = False
        x0 = self._load_inputs(state, scenario)
        c.w0[:] = self._initial_guess(x0)
        rc, dt = c.run_prep()
        self._prep_time_s = dt
        self._prepared = rc == 0
        self._grad_inputs = (state, scenario)      # whose p the cost gradient in c.grad has
        self._speculation = None

    def prefetch(self, state: VehicleState, scenario: ScenarioInfo, warm_qp: bool = True) -> None:
        """prepare() from the latest snapshot; with warm_qp, one throw-away QP on it as well:
        between two 35 ms ticks other processes evict the solver's code and data from the
        caches, which made a solve in the ECU twice as slow as back to back (speculate() does
        this job closer to the tick, and keeps its answer when it is still the right one)."""
        self.prepare(state, scenario)
        if self._prepared and warm_qp:
            c, nx = self._c, self.layout.nx
            c.dlbx[:nx] = 0.0
            c.dubx[:nx] = 0.0
            c.run_qp()

    def speculate(self, state: VehicleState, scenario: ScenarioInfo) -> None:
        """The feedback phase ahead of the tick on the latest snapshot. If that is still the
        latest snapshot at the tick (and the issued brake command the same), solve_c() returns
        this answer instead of solving again: the same inputs give the same step, so the
        command is the one a solve after the tick would give, only sooner. Otherwise the
        feedback runs again at the tick, on caches this run has just warmed."""
        if not self._prepared:
            return
        raw = self._feedback(state, scenario)
        self._speculation = (state, scenario, None if self._issued_tb is None else self._issued_tb.copy(), raw)

    def solve(self, state: VehicleState, scenario: ScenarioInfo) -> SolveResult:
        """Both phases on one snapshot: one full SQP step, as CasADi's sqpmethod would take."""
        self.prepare(state, scenario)
        return self.finish(self.solve_c(state, scenario))

    def solve_c(self, state: VehicleState, scenario: ScenarioInfo) -> RawSolve:
        """Feedback phase (at the tick): x_0 of this snapshot pins the first block of the step,
        HPIPM solves the prepared QP (prepares first if nothing is prepared; returns the
        speculation's answer if it was for this snapshot)."""
        spec, self._speculation = self._speculation, None
        if (spec is not None and self._prepared and spec[0] is state and spec[1] is scenario
                and (spec[2] is None) == (self._issued_tb is None)
                and (spec[2] is None or np.array_equal(spec[2], self._issued_tb))):
            self._prepared = False
            self.speculation_hits += 1
            return spec[3]
        if not self._prepared:
            self.prepare(state, scenario)
            if not self._prepared:
                return RawSolve(1, 0, 0, 1, self._prep_time_s, 0.0)     # prep's C call failed: no QP on its outputs
        self._prepared = False
        return self._feedback(state, scenario)

    def _feedback(self, state: VehicleState, scenario: ScenarioInfo) -> RawSolve:
        c = self._c
        self._load_measurement(state, scenario)
        if state is self._grad_inputs[0] and scenario is self._grad_inputs[1]:
            # c.grad already has this p: x_0 alone, pinned, the QP, in one C call
            rc, qp_status, qp_iter, dt = c.run_feedback_x0()
        else:
            # a newer snapshot than the preparation's: its reference in the cost, exactly (the
            # cost is the only place p enters besides the prepared dynamics and constraints)
            t0 = time.perf_counter()                              # the C calls, as run_feedback_x0 times them
            _call(c.online_tick)
            _call(c.cost_gradient)
            self._grad_inputs = (state, scenario)
            c.pin_x0()
            rc, qp_status, qp_iter, _ = c.run_qp()
            dt = time.perf_counter() - t0
        return RawSolve(rc, qp_status, qp_iter, 1, self._prep_time_s + dt, dt)

    def first_command(self, raw: RawSolve):
        """(road_wheel_angle_cmd_rad, brake torques [N m] array) of step 1 of the QP solve_c()
        just returned, or None when it is not usable (the same test as finish())."""
        c, lay = self._c, self.layout
        if not self._usable(raw):
            return None
        i = lay.x_index(1)
        angle = min(max(float(c.w0[i + L.DELTA] + c.dw[i + L.DELTA]), -limits.ROAD_WHEEL_ANGLE_MAX_RAD),
                    limits.ROAD_WHEEL_ANGLE_MAX_RAD)
        if not lay.has_brakes:
            return angle, np.zeros(4)
        cal = slice(i + L.TB_CAL.start, i + L.TB_CAL.stop)
        tb = (c.w0[cal] + c.dw[cal]) * L.TORQUE_SCALE_NM
        return angle, np.clip(tb, 0.0, limits.BRAKE_TORQUE_MAX_NM)

    def _usable(self, raw: RawSolve) -> bool:
        c = self._c
        return raw.rc == 0 and raw.qp_status == 0 and bool(np.isfinite(c.dw).all()) and math.isfinite(c.f[0])

    def finish(self, raw: RawSolve) -> SolveResult:
        """The SolveResult of the step solve_c() returned: the new iterate w0 + dw, the plan
        and the warm start of the next cycle."""
        lay, c, nx = self.layout, self._c, self.layout.nx
        np.add(c.w0, c.dw, out=c.x)
        c.lbx[:nx] = c.w0[:nx] + c.dlbx[:nx]         # the NLP's bounds with x_0 pinned, for tests and tools
        c.ubx[:nx] = c.lbx[:nx]
        status = SolveStatus.of(raw.rc, raw.qp_status)
        if status == SolveStatus.OK and not self._usable(raw):
            status = SolveStatus.NON_FINITE_PLAN
        ok = status == SolveStatus.OK
        X, U = lay.split(c.x.copy())
        if ok:
            self._plan_x, self._plan_u = X, U
            self._warm = c.x.copy()
            self.plan_age = 0
        else:
            self.plan_age += 1
            if self._plan_x is not None:
                # warm start the next solve from the last feasible plan, shifted to now
                w = lay.join(self._plan_x, self._plan_u)
                for _ in range(self.plan_age - 1):
                    Xp, Up = lay.split(w)
                    w = lay.join(np.vstack([Xp[1:], Xp[-1:]]), np.vstack([Up[1:], Up[-1:]]))
                self._warm = w
            else:
                self._warm = None
        Xo, Uo = X.copy(), U[:, :lay.nc].copy()
        if lay.has_brakes:
            Xo[:, L.TB] *= L.TORQUE_SCALE_NM
            Uo[:, 1:5] *= L.TORQUE_SCALE_NM
        return SolveResult(ok=ok, status=status, iterations=int(raw.sqp_iterations), qp_iterations=int(raw.qp_iterations),
                           cost=float(c.f[0]), solve_time_s=raw.solve_time_s, feedback_time_s=raw.feedback_time_s, plan_x=Xo, plan_u=Uo,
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
        angle = float(np.clip(xk[L.DELTA], -limits.ROAD_WHEEL_ANGLE_MAX_RAD, limits.ROAD_WHEEL_ANGLE_MAX_RAD))
        if self.layout.has_brakes:
            tb = tuple(float(np.clip(xk[L.TB_CAL.start + j] * L.TORQUE_SCALE_NM, 0.0, limits.BRAKE_TORQUE_MAX_NM[j]))
                       for j in range(4))
        else:
            tb = (0.0, 0.0, 0.0, 0.0)
        self._issued_tb = np.array(tb) if self.layout.has_brakes else None
        return angle, tb

    # --- for tests and tools ---------------------------------------------------------------
    def iterate_in_place(self, n_iter: int) -> SolveResult:
        """n_iter more full SQP steps on the last problem (same x_0 and p, no shift), each a
        prep + qp at the current iterate: with enough of them, the NLP's KKT point."""
        c, nx = self._c, self.layout.nx
        x0 = c.lbx[:nx].copy()
        qp_total, t_total, raw = 0, 0.0, None
        for _ in range(n_iter):
            c.w0[:] = c.x
            rc, dt_prep = c.run_prep()
            np.subtract(x0, c.w0[:nx], out=c.dlbx[:nx])
            c.dubx[:nx] = c.dlbx[:nx]
            rc_qp, qs, qi, dt = c.run_qp()
            qp_total += qi
            t_total += dt_prep + dt
            raw = RawSolve(rc or rc_qp, qs, qp_total, n_iter, t_total, dt)
            np.add(c.w0, c.dw, out=c.x)
            if not self._usable(raw):
                break
        return self.finish(raw)
