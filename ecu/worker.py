"""The solver in its own thread, so the scheduler can send on time whatever happens.

The C solve runs through ctypes, which releases the GIL, so the scheduler's wake-up is
not held up by it. Fault injection for tests lives here, on the real path: an added
delay after the solve (the scheduler then misses its send deadline and falls back), or
a forced failure (the result is refused like an infeasible one).
"""

import threading
import time
from dataclasses import dataclass

import numpy as np

from dbc.limits import BRAKE_TORQUE_MAX_NM, ROAD_WHEEL_ANGLE_MAX_RAD
from ecu import layout as L


@dataclass
class Injection:
    """Test hook: every `every`-th job from `start` on, at most `count` times (0 = unlimited)."""
    delay_s: float = 0.0
    delay_every: int = 0
    fail_every: int = 0
    start: int = 0
    count: int = 0
    delays_done: int = 0
    failures_done: int = 0

    def _due(self, job: int, every: int, done: int) -> bool:
        return every > 0 and job >= self.start and (job - self.start) % every == 0 and (self.count == 0 or done < self.count)


@dataclass
class Outcome:
    job: int
    result: object            # ecu.controller.SolveResult, None when refused before the C call
    plan: np.ndarray | None   # (N, 5): road-wheel angle and four brake torques for steps 1..N
    error: str | None
    injected_failure: bool
    started_s: float = 0.0    # monotonic: the worker picked the job up
    ready_s: float = 0.0      # monotonic: the command was ready (C call returned, injected delay served)
    sent_s: float | None = None   # monotonic: its command frames were handed to the bus by the worker


def plan_commands(plan_x: np.ndarray, has_brakes: bool) -> np.ndarray:
    """(N, 5) setpoints for steps 1..N of a plan: road-wheel angle (state delta) and the commanded
    brake torques Tb_cal (N m), clipped to the shared limits like Controller.command."""
    plan = np.zeros((len(plan_x) - 1, 5))
    plan[:, 0] = np.clip(plan_x[1:, L.DELTA], -ROAD_WHEEL_ANGLE_MAX_RAD, ROAD_WHEEL_ANGLE_MAX_RAD)
    if has_brakes:
        plan[:, 1:] = np.clip(plan_x[1:, L.TB_CAL], 0.0, BRAKE_TORQUE_MAX_NM)
    return plan


class SolverWorker:
    def __init__(self, controller, injection: Injection | None = None, history: int = 1 << 17, deliver=None):
        self.controller = controller
        # deliver(job, angle_rad, brake_nm) -> monotonic send time or None (ecu.output.OutputSlot.deliver):
        # called in the worker thread with a feasible command as soon as the C call returns, before
        # the plan and the warm start are built, so it reaches the bus without a thread hand-over
        self.deliver = deliver
        # wall time of every finished C solve (preparation + feedback) and of its feedback
        # phase alone (the part after the tick), late ones included (fixed size: no growth)
        self.solve_times_s = np.full(history, np.nan)
        self.feedback_times_s = np.full(history, np.nan)
        self.solves = 0
        self.injection = injection or Injection()
        self._cv = threading.Condition()
        self._job = None          # (job id, state, scenario, reset, issued_brake_nm)
        self._outcome = None
        self.busy = False
        self._prefetch = None     # (kind, state, scenario, issued_brake_nm, warm_qp): work ahead of the tick
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="ecu-solver", daemon=True)
        self._thread.start()

    def post(self, job: int, state, scenario, reset: bool = False, issued_brake_nm=None) -> bool:
        with self._cv:
            if self.busy:
                return False
            self.busy = True
            self._job = (job, state, scenario, reset, issued_brake_nm)
            self._outcome = None
            self._cv.notify_all()
            return True

    def prefetch(self, state, scenario, issued_brake_nm=None, warm_qp: bool = True) -> None:
        """Ask for the preparation phase on the latest snapshot (ecu.controller.Controller.prefetch)
        while idle; a job posted meanwhile runs right after it."""
        self._ahead(("prefetch", state, scenario, issued_brake_nm, warm_qp))

    def speculate(self, state, scenario, issued_brake_nm=None) -> None:
        """Ask for the feedback phase ahead of the tick (ecu.controller.Controller.speculate)."""
        self._ahead(("speculate", state, scenario, issued_brake_nm, False))

    def _ahead(self, request) -> None:
        with self._cv:
            if not self.busy:
                self._prefetch = request
                self._cv.notify_all()

    def wait(self, job: int, deadline_s: float, clock=time.monotonic):
        """The outcome of `job` if it is ready by `deadline_s` (monotonic), else None."""
        with self._cv:
            while self._outcome is None or self._outcome.job != job:
                remaining = deadline_s - clock()
                if remaining <= 0:
                    return None
                self._cv.wait(remaining)
            return self._outcome

    def solve_now(self, job: int, state, scenario, reset: bool = False, issued_brake_nm=None) -> Outcome:
        """Synchronous solve in the caller's thread (lockstep)."""
        return self._solve(job, state, scenario, reset, issued_brake_nm)

    def stop(self):
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(1.0)

    def _prepare(self, kind, state, scenario, issued_brake_nm, warm_qp):
        ctrl = self.controller
        if issued_brake_nm is not None:
            ctrl.note_issued(issued_brake_nm)
        try:
            if kind == "prefetch":
                ctrl.prefetch(state, scenario, warm_qp=warm_qp)
            else:
                ctrl.speculate(state, scenario)
        except ValueError:
            pass                             # a non-finite snapshot: the tick's solve refuses it and says why

    def _solve(self, job, state, scenario, reset, issued_brake_nm, deliver=None) -> Outcome:
        started = time.monotonic()
        ctrl, inj = self.controller, self.injection
        if reset:
            ctrl.reset()
        if issued_brake_nm is not None:
            ctrl.note_issued(issued_brake_nm)   # the Tb_cal memory is what actually went out (fallback steps too)
        try:
            raw = ctrl.solve_c(state, scenario)
            error = None
        except ValueError as exc:          # non-finite input: refused before the C call
            raw, error = None, str(exc)
        injected_failure = inj._due(job, inj.fail_every, inj.failures_done)
        if injected_failure:
            inj.failures_done += 1
        command = ctrl.first_command(raw) if raw is not None and not injected_failure else None
        injected_delay = inj._due(job, inj.delay_every, inj.delays_done) and inj.delay_s > 0
        if injected_delay:
            inj.delays_done += 1
            time.sleep(inj.delay_s)
        ready = time.monotonic()
        sent = deliver(job, *command) if deliver is not None and command is not None else None
        # after the command is out: the plan (fallback steps), the warm start, the records
        result = ctrl.finish(raw) if raw is not None else None
        plan = None
        if result is not None and result.ok and not injected_failure:
            plan = plan_commands(result.plan_x, ctrl.layout.has_brakes)
        if result is not None:
            self.solve_times_s[self.solves % len(self.solve_times_s)] = result.solve_time_s
            self.feedback_times_s[self.solves % len(self.feedback_times_s)] = result.feedback_time_s
            self.solves += 1
        return Outcome(job, result, plan, error, injected_failure, started, ready, sent)

    def _run(self):
        while True:
            with self._cv:
                while self._job is None and self._prefetch is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                job, self._job = self._job, None
                prefetch, self._prefetch = self._prefetch, None
            if job is None:
                if prefetch is not None:
                    self._prepare(*prefetch)
                continue
            outcome = self._solve(*job, deliver=self.deliver)
            with self._cv:
                self._outcome = outcome
                self.busy = False
                self._cv.notify_all()
