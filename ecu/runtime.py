"""`ecu run`: the NMPC as an ECU runs it, on the bus, in a strict 35 ms cycle.

Per cycle k (tick = t0 + k * 35 ms on CLOCK_MONOTONIC):
  0. 4.5 ms before the tick the worker runs the preparation phase of the RTI step on the
     latest snapshot (ecu.controller.Controller.prefetch), 2 ms before it the feedback phase
     on the then latest snapshot and on each newer one up to 1 ms before the tick
     (Controller.speculate), whose answer the tick keeps if it was for the tick's snapshot
     (the same inputs give the same step);
  1. take the latest consistent, valid vehicle-state snapshot and the scenario;
  2. stale or invalid inputs -> FAULT: safe commands (brakes released with a ramp,
     steering held); INIT until the first valid inputs;
  3. otherwise post the feedback phase to the worker, which sends a feasible, finite
     command itself at the send slot or the moment it is ready (ACTIVE), and wait for its
     outcome until the send deadline; a late one is a deadline miss and an
     infeasible one a solver failure: either way the next step of the last feasible
     plan goes out on time (FALLBACK);
  4. command frames, then ECU_STATUS / ECU_COUNTERS / ECU_TIMING / ECU_REF.
Lockstep: the tick is a new plant sample instead of the wall clock; the solve runs
synchronously (deterministic), deadlines are not judged.

Faults from outside: a bus that is down or a receive thread that died is FAULT like stale
inputs; a bus given up on (dbc.bus.ResilientBus) or a plant silent for PLANT_GONE_EXIT_S ends
the run with a summary and `stop_reason`. When the brakes actually applied (VEH_BRAKE) have
fallen well below what was sent (the gate released them after lost commands) or after FAULT,
the brake rate limits start from the applied torques, so the ECU and the gate meet again.
"""

import gc
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from dbc import integrity, messages
from dbc.codec import Packer
from dbc.limits import BRAKE_REMEET_GAP_NM, ECU_CYCLE_S, GATE_BRAKE_RELEASE_NMPS
from dbc.process import RT_PRIORITY_ECU, emit_summary, stop_on_signals
from dbc.reference import lane_change_reference
from ecu import rt
from ecu.inputs import InputMonitor
from ecu.scheduler import CycleClock, sleep_until
from ecu.worker import Injection, SolverWorker

SEND_DEADLINE_S = 0.010          # a new solution must be ready 10 ms after the tick, else fallback
SEND_SLOT_S = 0.0022             # commands ready earlier leave at tick + 2.2 ms (a fixed output instant); timing-bench,
                                 # 5 interleaved runs each, slot 1.8 / 2.2 / 2.5 ms: latency p99 median 2.11 / 2.47-2.52 / 2.68 ms,
                                 # period p99 dev median 0.50 / 0.25-0.38 / 0.26 ms (worst 0.93 / 0.88 / 0.35): 2.2 leaves room in both
PREFETCH_LEAD_S = 0.0045         # the RTI preparation phase this long before the tick (0: off, both phases after it)
SPECULATE_LEAD_S = 0.002         # the feedback phase ahead on the latest snapshot, kept if still the latest at the tick (0: off)
RESPECULATE_STOP_S = 0.001       # ... and again on each newer snapshot until this long before the tick (then wait_next's spin)
STATE_STALE_S = 0.030            # 3 periods of the 10 ms state frames: older ones are not solved on ...
STATE_HOLD_S = 0.070             # ... but bridged by the last feasible plan up to this age (two cycles), then FAULT
LATE_START_S = 0.001             # a wake-up later than this after the tick is an overrun
FAULT_BRAKE_RELEASE_NMPS = GATE_BRAKE_RELEASE_NMPS
GC_SLACK_S = 0.020               # young-generation collection only with this much slack left in the cycle
GC_EVERY_CYCLES = 20
HISTORY = 1 << 17                # per-cycle records kept (ring): 76 min at 35 ms, fixed memory
LOCKSTEP_IDLE_EXIT_S = 10.0      # lockstep: stop when the plant has been silent this long
PLANT_GONE_EXIT_S = 5.0          # real time: stop (summary, rc 1) when the plant has been silent this long (model s)
RSS_EVERY_CYCLES = 250           # resident-memory sample for the summary (memory must not grow)
MODE = {name: i for i, name in enumerate(messages.ECU_MODES)}
STATUS = {name: i for i, name in enumerate(messages.SOLVER_STATUS)}


def _dbc_solver_status(result) -> int:
    """Controller status -> the DBC's solver_status value table."""
    if result.ok:
        return STATUS["OK"]
    return {1: STATUS["MAX_ITER"], 3: STATUS["NON_FINITE"], 11: STATUS["NON_FINITE"]}.get(result.status, STATUS["QP_FAIL"])


@dataclass
class Counters:
    cycles: int = 0
    deadline_misses: int = 0
    overruns: int = 0
    skipped_slots: int = 0
    solver_failures: int = 0
    fallback_cycles: int = 0
    fault_cycles: int = 0
    stale_input_cycles: int = 0
    init_cycles: int = 0
    held_cycles: dict = field(default_factory=lambda: {"stale": 0, "conflict": 0})   # FALLBACK without a solve
    consecutive_misses: int = 0
    consecutive_misses_max: int = 0
    max_lateness_s: float = 0.0
    mode_changes: list = field(default_factory=list)


class History:
    """Fixed-size per-cycle records (no growth over a long run)."""
    FIELDS = ("tick_s", "lateness_s", "latency_s", "input_age_s", "mode", "sent_s",
              "to_worker_s", "worker_s", "to_send_s")

    def __init__(self, size: int = HISTORY):
        self.size = size
        self.n = 0
        self.data = {name: np.full(size, np.nan) for name in self.FIELDS}

    def add(self, **values):
        i = self.n % self.size
        for name, value in values.items():
            self.data[name][i] = value
        self.n += 1

    def valid(self, name: str) -> np.ndarray:
        column = self.data[name][: min(self.n, self.size)]
        return column[np.isfinite(column)]


def _pct(values, q):
    return round(float(np.percentile(values, q)) * 1e3, 4) if len(values) else None


class EcuRuntime:
    def __init__(self, bus, controller, lockstep=False, injection=None, send_deadline_s=SEND_DEADLINE_S, send_slot_s=SEND_SLOT_S,
                 prefetch_lead_s=PREFETCH_LEAD_S, speculate_lead_s=SPECULATE_LEAD_S,
                 stale_s=STATE_STALE_S, max_cycles=None, time_dilation=1.0, stay_after_end=False):
        self.bus = bus
        self.controller = controller
        self.lockstep = lockstep
        self.time_dilation = time_dilation      # wall s per model s (emulated guests); scales every wall-clock bound
        self.period_s = ECU_CYCLE_S * time_dilation
        self.send_deadline_s = send_deadline_s * time_dilation
        self.send_slot_s = min(send_slot_s, send_deadline_s) * time_dilation
        self.prefetch_lead_s = prefetch_lead_s * time_dilation
        self.speculate_lead_s = min(speculate_lead_s, prefetch_lead_s) * time_dilation
        self.respeculate_stop_s = RESPECULATE_STOP_S * time_dilation
        self.stale_s = stale_s * time_dilation
        self.late_start_s = LATE_START_S * time_dilation
        self.max_cycles = max_cycles
        self.inputs = InputMonitor(bus)
        self.worker = SolverWorker(controller, injection or Injection(), deliver=self._deliver)
        self._send_lock = threading.RLock()  # the worker and the scheduler both send frames
        self._open_cycle = None              # the cycle whose command the worker may still send
        self._delivered = None               # (cycle, send time) of the last command the worker sent
        self._send_at_s = 0.0                # the open cycle's send slot (monotonic)
        self.packer = Packer()
        self.counters = Counters()
        self.history = History()
        self.mode = MODE["INIT"]
        self.stop_requested = False
        self.plan = None                 # (N, 5) commands of the last feasible plan
        self.plan_k = None               # cycle at which that plan's solve started
        self.sent_angle = 0.0
        self.sent_brake = np.zeros(4)
        self.had_valid_inputs = False
        self.need_reset = True
        self.rt_notes = {}
        self.rss = []
        self.send_errors = 0
        self.last_outcome = None
        self.errors = []
        self.stop_reason = None          # why the run ended on its own (None: signal, cycle count or lockstep end)
        self.scenario_ended = False      # the plant announced the end (PLANT_STATUS ENDED): a clean end
        self.stay_after_end = stay_after_end
        self.fault_cause = None          # the latest reason for FAULT other than stale inputs
        self.remeets = 0                 # cycles whose rate limits started from VEH_BRAKE

    # --- helpers ------------------------------------------------------------------------------
    def _set_mode(self, mode: int, k: int):
        if mode != self.mode:
            self.counters.mode_changes.append((k, messages.ECU_MODES[mode]))
            self.mode = mode

    def _send(self, frames):
        with self._send_lock:
            for frame in frames:
                try:
                    self.bus.send(frame)
                except Exception:
                    self.send_errors += 1

    def _send_at(self, frames, at_s: float | None) -> float:
        """Hand the frames to the bus at the monotonic instant at_s (at once when it has passed,
        or when None); returns the time they were handed over. The one output path of both the
        worker (solutions) and the scheduler (fallback steps, FAULT commands)."""
        if at_s is not None:
            sleep_until(at_s)
        self._send(frames)
        return time.monotonic()

    def _command_frames(self, k: int, angle: float, brake):
        return messages.transmitted_command_frames(self.packer, messages.Command(k, angle, tuple(float(b) for b in brake)))

    def _deliver(self, job: int, angle: float, brake) -> float | None:
        """Worker thread, the moment a feasible command is ready: its frames go to the bus at the
        send slot (tick + slot) if it is early, at once if it is later, with no hand-over to the
        scheduler in between. Once the scheduler has closed the cycle at its send deadline the
        command is dropped (the fallback has gone out) and None is returned."""
        frames = self._command_frames(job, angle, brake)      # packed before the slot: only the write is at the instant
        with self._send_lock:
            if self._open_cycle != job:
                return None
            sent = self._send_at(frames, self._send_at_s)
            self._open_cycle = None
            self._delivered = (job, sent)
            return sent

    def _rate_start(self, state, reset: bool):
        """Brake torques the next command's rate limits start from: what was sent, or the torques
        applied (VEH_BRAKE) where those are lower after a FAULT or a gate release."""
        if state is None:
            return self.sent_brake.copy()
        applied = np.asarray(state.brake_torque_nm, float)
        if reset or np.any(self.sent_brake - applied > BRAKE_REMEET_GAP_NM):
            return np.minimum(self.sent_brake, applied)
        return self.sent_brake.copy()

    def _bus_fault(self) -> str | None:
        """Why the inputs cannot be trusted apart from their age: the bus down, the receive thread dead."""
        if getattr(self.bus, "down", False):
            return f"bus down ({self.bus.cause})"
        return self.inputs.error

    def _degraded(self, fresh: bool, input_age: float, bus_fault) -> tuple:
        """(hold, fault cause): run this cycle on the last feasible plan without a solve, as a deadline
        miss does. 'conflict': a second sender on the state stream (dbc.integrity), up to
        CONFLICT_FAULT_S, then FAULT with the cause; 'stale': inputs older than the stale limit but not
        than STATE_HOLD_S (a few lost frames, issue #11)."""
        if not self.had_valid_inputs or bus_fault or self.plan is None:
            return None, None
        conflict = self.inputs.conflict(self.inputs.clock())
        if conflict is not None:
            if conflict[0] > integrity.CONFLICT_FAULT_S * self.time_dilation:
                return None, f"{conflict[1]} for more than {integrity.CONFLICT_FAULT_S:.2f} s"
            return "conflict", None
        if not fresh and not self.lockstep and not self.need_reset and input_age <= STATE_HOLD_S * self.time_dilation:
            return "stale", None
        return None, None

    def _plant_ended(self) -> bool:
        """The plant has announced the end of its scenario (PLANT_STATUS ENDED): a clean end."""
        if self.inputs.plant_state == "ENDED" and not self.stay_after_end and self.had_valid_inputs:
            if not self.scenario_ended:
                print("ecu: the plant announced the end of the scenario; stopping", file=sys.stderr, flush=True)
            self.scenario_ended = True
        return self.scenario_ended

    def _check_stop(self, now_s: float) -> bool:
        """The run ends on its own when the plant announces the end of the scenario (a clean end,
        unless stay_after_end), or with a stop_reason when the bus is given up or the plant has
        gone silent (real time)."""
        if self._plant_ended():
            return True
        if getattr(self.bus, "gave_up", False):
            self.stop_reason = f"bus {self.bus.spec} given up after {self.bus.give_up_s:.1f} s ({self.bus.cause})"
        elif not self.lockstep and self.had_valid_inputs and not getattr(self.bus, "down", False):
            _, state_rx, _ = self.inputs.latest()
            if state_rx is not None and now_s - state_rx > PLANT_GONE_EXIT_S * self.time_dilation:
                self.stop_reason = f"plant silent for more than {PLANT_GONE_EXIT_S:.1f} s"
        if self.stop_reason:
            print(f"ecu: stopping: {self.stop_reason}", file=sys.stderr, flush=True)
        return self.stop_reason is not None

    def _fallback_command(self, k: int):
        if self.plan is None:
            return self._safe_command()
        j = min(k - self.plan_k, len(self.plan) - 1)       # plan row 0 is step 1
        row = self.plan[max(j, 0)]
        return float(row[0]), row[1:].copy()

    def _safe_command(self):
        release = FAULT_BRAKE_RELEASE_NMPS * ECU_CYCLE_S      # per cycle, in model time
        return self.sent_angle, np.maximum(self.sent_brake - release, 0.0)

    def _telemetry(self, k, solver_status, outcome, latency_s, input_age_s, lateness_s, scenario, state):
        c = self.counters
        result = outcome.result if outcome is not None else None
        solve_s = result.solve_time_s if result is not None else 0.0
        frames = [
            self.packer.pack("ECU_STATUS", {
                "ecu_mode": self.mode, "solver_status": solver_status,
                "sqp_iterations": result.iterations if result is not None else 0,
                "qp_iterations": result.qp_iterations if result is not None else 0,
                "solve_time": solve_s, "ecu_cycle": k % 65536, "consecutive_misses": c.consecutive_misses}, saturate=True),
            self.packer.pack("ECU_COUNTERS", {
                "deadline_miss_count": c.deadline_misses, "overrun_count": c.overruns + c.skipped_slots,
                "fallback_cycle_count": c.fallback_cycles, "stale_input_count": c.stale_input_cycles,
                "rejected_frame_count": self.inputs.rejected_frames}, saturate=True),
            self.packer.pack("ECU_TIMING", {
                "solver_failure_count": c.solver_failures, "max_lateness": c.max_lateness_s,
                "cycle_latency": latency_s, "input_age": input_age_s if np.isfinite(input_age_s) else 0.1023,
                "wakeup_lateness": max(lateness_s, 0.0)}, saturate=True),
        ]
        if scenario is not None and state is not None:
            y, psi, r = lane_change_reference(state.x_m, state.vx_mps, scenario.ref_amplitude_m,
                                              scenario.ref_slope_per_m, scenario.ref_inflection_x_m)
            frames.append(self.packer.pack("ECU_REF", {"y_ref": float(y), "psi_ref": float(psi), "r_ref": float(r)},
                                           saturate=True))
        self._send(frames)

    # --- one cycle ------------------------------------------------------------------------------
    def cycle(self, k: int, tick_s: float, lateness_s: float):
        c = self.counters
        c.cycles += 1
        c.max_lateness_s = max(c.max_lateness_s, lateness_s)
        if lateness_s > self.late_start_s and not self.lockstep:
            c.overruns += 1
        if self.lockstep:
            state, state_rx, scenario = self.inputs.latest()
            input_age = 0.0
            fresh = state is not None and scenario is not None
        else:
            state, state_rx, scenario = self.inputs.latest()
            input_age = tick_s - state_rx if state_rx is not None else float("inf")
            fresh = state is not None and scenario is not None and input_age <= self.stale_s
        bus_fault = self._bus_fault()
        if bus_fault:
            fresh = False
            if bus_fault != self.fault_cause and self.had_valid_inputs:
                self.fault_cause = bus_fault
        hold, cause = self._degraded(fresh, input_age, bus_fault)
        if cause:
            fresh, self.fault_cause = False, cause
        outcome = None
        solver_status = STATUS["NOT_RUN"]
        command = None
        if hold:
            c.held_cycles[hold] += 1
            c.fallback_cycles += 1
            self._set_mode(MODE["FALLBACK"], k)
            command = self._fallback_command(k)
        elif not fresh:
            if self.had_valid_inputs:
                c.stale_input_cycles += 1
                c.fault_cycles += 1
                self._set_mode(MODE["FAULT"], k)
                self.need_reset = True
                command = self._safe_command()
            else:
                c.init_cycles += 1
        else:
            self.had_valid_inputs = True
            reset, self.need_reset = self.need_reset, False
            issued = self._rate_start(state, reset)
            if not np.array_equal(issued, self.sent_brake):
                self.remeets += 1
            if self.lockstep:
                outcome = self.worker.solve_now(k, state, scenario, reset, issued)
            else:
                with self._send_lock:
                    self._open_cycle, self._send_at_s = k, tick_s + self.send_slot_s
                if self.worker.post(k, state, scenario, reset, issued):
                    # the worker sends a feasible command itself (_deliver); the scheduler waits
                    # until the send deadline, then closes the cycle: from then on only the fallback
                    outcome = self.worker.wait(k, tick_s + self.send_deadline_s)
                with self._send_lock:
                    self._open_cycle = None
                    delivered = self._delivered is not None and self._delivered[0] == k
                if outcome is None and delivered:
                    # sent just as the deadline came: the plan follows within microseconds
                    outcome = self.worker.wait(k, tick_s + self.period_s - self.prefetch_lead_s)
            if outcome is None:
                c.deadline_misses += 1
                c.consecutive_misses += 1
                solver_status = STATUS["TIMEOUT"]
            else:
                c.consecutive_misses = 0
                if outcome.injected_failure:
                    solver_status = STATUS["INJECTED_FAIL"]
                elif outcome.result is None:
                    solver_status = STATUS["NON_FINITE"]
                    if len(self.errors) < 20:
                        self.errors.append(outcome.error)
                else:
                    solver_status = _dbc_solver_status(outcome.result)
                if outcome.plan is not None:
                    self.plan, self.plan_k = outcome.plan, k
                    command = (float(outcome.plan[0, 0]), outcome.plan[0, 1:].copy())
                    self._set_mode(MODE["ACTIVE"], k)
                else:
                    c.solver_failures += 1
            c.consecutive_misses_max = max(c.consecutive_misses_max, c.consecutive_misses)
            if command is None:
                c.fallback_cycles += 1
                self._set_mode(MODE["FALLBACK"], k)
                command = self._fallback_command(k)
        sent_s = float("nan")
        latency = 0.0
        if command is not None:
            angle, brake = command
            if outcome is not None and outcome.sent_s is not None:
                sent_s = outcome.sent_s                       # the worker sent it
            else:
                # a fallback step or a FAULT command: at the same output instant as a solution
                # (no earlier, so a mode change does not jolt the rhythm; at once when past it)
                sent_s = self._send_at(self._command_frames(k, angle, brake),
                                       None if self.lockstep else tick_s + self.send_slot_s)
            latency = sent_s - tick_s if not self.lockstep else 0.0
            self.sent_angle, self.sent_brake = angle, np.asarray(brake, float)
        self.last_outcome = outcome
        self._telemetry(k, solver_status, outcome, latency, input_age, lateness_s, scenario, state)
        self.history.add(tick_s=tick_s, lateness_s=lateness_s, latency_s=latency if command is not None else np.nan,
                         input_age_s=input_age if fresh else np.nan,
                         mode=self.mode, sent_s=sent_s,
                         # where the latency goes: tick -> worker start, worker start -> command ready
                         # (Python + C), ready -> frames sent (packing, the wait for the slot, the write)
                         to_worker_s=outcome.started_s - tick_s if outcome is not None and not self.lockstep else np.nan,
                         worker_s=outcome.ready_s - outcome.started_s if outcome is not None else np.nan,
                         to_send_s=sent_s - outcome.ready_s if outcome is not None and not self.lockstep else np.nan)

    # --- loops --------------------------------------------------------------------------------
    def _gc_in_slack(self, k: int, next_tick_s: float):
        if k % GC_EVERY_CYCLES == 0 and next_tick_s - time.monotonic() > GC_SLACK_S:
            gc.collect(0)
        if k % RSS_EVERY_CYCLES == 0:
            self.rss.append(rt.rss_bytes())

    def run_realtime(self):
        clock = CycleClock(self.period_s)
        clock.start()
        while not self.stop_requested and (self.max_cycles is None or self.counters.cycles < self.max_cycles):
            next_tick = clock.t0 + clock.k * self.period_s
            if self.prefetch_lead_s > 0:
                sleep_until(next_tick - self.prefetch_lead_s)
                state, _, scenario = self.inputs.latest()
                if state is not None and scenario is not None and not self.need_reset:
                    self.worker.prefetch(state, scenario, self._rate_start(state, False), warm_qp=self.speculate_lead_s <= 0)
                if self.speculate_lead_s > 0:
                    sleep_until(next_tick - self.speculate_lead_s)
                    self._speculate_until(next_tick - self.respeculate_stop_s)
            tick = clock.wait_next()
            if self._plant_ended():      # before the cycle: one after the plant's end would only see stale inputs
                break
            self.counters.skipped_slots += tick.skipped
            self.cycle(tick.k, tick.tick_s, tick.lateness_s)
            if self._check_stop(tick.tick_s):
                break
            self._gc_in_slack(tick.k, clock.t0 + clock.k * self.period_s)

    def _speculate_until(self, stop_s: float):
        """The feedback phase ahead of the tick on the latest snapshot, and again on each newer
        one that comes in before `stop_s`: it then starts when the data is there rather than at
        the tick, and the tick keeps its answer (Controller.speculate). Measured with `hil
        timing-bench`, 10 interleaved runs each: with the re-runs 10/10 runs met both p99
        targets (the tick kept 86 % of the answers, median), without them 8/10 and 7/10 (88 %,
        but 48 % in the worst run)."""
        seen = self.inputs.snapshots
        state, _, scenario = self.inputs.latest()
        while True:
            if state is not None and scenario is not None and not self.need_reset:
                self.worker.speculate(state, scenario, self._rate_start(state, False))
            remaining = stop_s - time.monotonic()
            if remaining <= 0:
                return
            state, seen, scenario = self.inputs.wait_new_state(seen, remaining)
            if state is None:
                return

    def run_lockstep(self):
        """A cycle per new plant sample; a re-announced sample (same plant_step, sent while the
        plant waits for its first command) is used only while no command has gone out for it."""
        seen, commanded_step, k = 0, None, 0
        idle_since = time.monotonic()
        while not self.stop_requested and (self.max_cycles is None or self.counters.cycles < self.max_cycles):
            state, seen, _ = self.inputs.wait_new_state(seen, 0.5)
            if state is not None and (commanded_step is None or state.plant_step > commanded_step):
                idle_since = time.monotonic()
                self.cycle(k, state.sim_time_s, 0.0)
                if self.had_valid_inputs:
                    # k counts the commanded samples: an INIT cycle (a sample that came before the
                    # scenario, when the ECU joined after the plant's first announcement) does not
                    # shift the cycle numbers, so the commands are the same whoever started first
                    commanded_step = state.plant_step
                    k += 1
                self._gc_in_slack(k, float("inf"))
            # after the cycle: the plant's last sample is answered even when its ENDED is already
            # here (the trace of a lockstep run does not depend on which frame arrived first)
            if self._check_stop(time.monotonic()):
                break
            if state is None and self.had_valid_inputs and time.monotonic() - idle_since > LOCKSTEP_IDLE_EXIT_S:
                break

    def run(self, rt_priority=RT_PRIORITY_ECU, cpus=None) -> dict:
        self.warm_up_solve_ms = round(self.controller.warm_up() * 1e3, 3)   # before the first cycle
        self.inputs.start()
        self.rt_notes = rt.apply(rt_priority if not self.lockstep else None, cpus)
        rt.freeze_gc()
        self.rss.append(rt.rss_bytes())
        t_wall, t_cpu = time.monotonic(), time.process_time()
        try:
            (self.run_lockstep if self.lockstep else self.run_realtime)()
        finally:
            self.worker.stop()
            self.inputs.stop()
            gc.enable()
        self.rss.append(rt.rss_bytes())
        return self.summary(time.monotonic() - t_wall, time.process_time() - t_cpu)

    def summary(self, wall_s: float, cpu_s: float) -> dict:
        c, h = self.counters, self.history
        sent = h.valid("sent_s")
        periods = np.diff(sent) / self.time_dilation if len(sent) > 1 else np.array([])
        n_solves = min(self.worker.solves, len(self.worker.solve_times_s))
        solve = self.worker.solve_times_s[:n_solves]          # late ones too
        feedback = self.worker.feedback_times_s[:n_solves]
        return {
            "controller": self.controller.name, "mode": "lockstep" if self.lockstep else "realtime",
            "cycles": c.cycles, "deadline_misses": c.deadline_misses, "overruns": c.overruns,
            "skipped_slots": c.skipped_slots, "max_lateness_ms": round(c.max_lateness_s * 1e3, 4),
            "consecutive_misses_max": c.consecutive_misses_max, "solver_failures": c.solver_failures,
            "fallback_cycles": c.fallback_cycles, "fault_cycles": c.fault_cycles, "init_cycles": c.init_cycles,
            "held_cycles": dict(c.held_cycles),
            "stale_input_cycles": c.stale_input_cycles, "rejected_frames": self.inputs.rejected_frames,
            "rx": self.inputs.receiver.stats(), "snapshots": self.inputs.snapshots,
            "samples": self.inputs.assembly_stats(), "remeet_cycles": self.remeets,
            "stop_reason": self.stop_reason, "fault_cause": self.fault_cause, "scenario_ended": self.scenario_ended,
            "bus": self.bus.status() if hasattr(self.bus, "status") else None,
            "injected_delays": self.worker.injection.delays_done, "injected_failures": self.worker.injection.failures_done,
            "period_ms_mean": round(float(np.mean(periods)) * 1e3, 4) if len(periods) else None,
            "period_ms_p99_dev": _pct(np.abs(periods - ECU_CYCLE_S), 99) if len(periods) else None,
            "period_ms_max": round(float(np.max(periods)) * 1e3, 4) if len(periods) else None,
            "lateness_ms_p50": _pct(h.valid("lateness_s"), 50), "lateness_ms_p99": _pct(h.valid("lateness_s"), 99),
            "latency_ms_p50": _pct(h.valid("latency_s"), 50), "latency_ms_p99": _pct(h.valid("latency_s"), 99),
            "input_age_ms_p99": _pct(h.valid("input_age_s"), 99),
            "latency_parts_ms_p50": {part: _pct(h.valid(part + "_s"), 50) for part in ("to_worker", "worker", "to_send")},
            "latency_parts_ms_p99": {part: _pct(h.valid(part + "_s"), 99) for part in ("to_worker", "worker", "to_send")},
            "solves": self.worker.solves, "solve_ms_p50": _pct(solve, 50), "solve_ms_p99": _pct(solve, 99),
            "solve_ms_max": round(float(np.max(solve)) * 1e3, 4) if len(solve) else None,
            "feedback_ms_p50": _pct(feedback, 50), "feedback_ms_p99": _pct(feedback, 99),
            "speculation_hits": self.controller.speculation_hits,
            "mode_changes": c.mode_changes[:200], "final_mode": messages.ECU_MODES[self.mode],
            "rss_mb": [round(r / 2 ** 20, 2) for r in self.rss], "send_errors": self.send_errors,
            "input_errors": self.errors, "rt": self.rt_notes, "warm_up_solve_ms": getattr(self, "warm_up_solve_ms", None),
            "wall_time_s": round(wall_s, 3), "cpu_time_s": round(cpu_s, 3),
        }


def main(args) -> int:
    from dbc.bus import BusSpecError, ResilientBus
    from ecu.controller import Controller  # args.controller is one of CONTROLLERS (ecu/cli.py choices)
    try:
        controller = Controller.load(args.controller, build_if_missing=True, progress=True)
    except (OSError, RuntimeError) as exc:
        print(f"ecu run: no {args.controller} solver: {str(exc).splitlines()[0]}; run `ecu build {args.controller}` "
              f"where the cache ({exc.filename if isinstance(exc, OSError) and exc.filename else 'HIL_CACHE_DIR'}) is writable",
              file=sys.stderr)
        return 2
    try:
        bus = ResilientBus(args.bus, who="ecu", give_up_s=args.bus_give_up_s)
    except BusSpecError as exc:
        print(f"ecu run: {exc}", file=sys.stderr)
        return 2
    injection = Injection(delay_s=args.inject_delay_ms / 1e3, delay_every=args.inject_delay_every,
                          fail_every=args.inject_failure_every, start=args.inject_start, count=args.inject_count)
    runtime = EcuRuntime(bus, controller, lockstep=args.lockstep, injection=injection,
                         send_deadline_s=args.send_deadline_ms / 1e3, send_slot_s=args.send_slot_ms / 1e3,
                         prefetch_lead_s=args.prefetch_lead_ms / 1e3, speculate_lead_s=args.speculate_lead_ms / 1e3,
                         max_cycles=args.cycles,
                         time_dilation=args.time_dilation, stay_after_end=args.stay_after_end)

    stop_on_signals(runtime)
    print(f"ecu: {args.controller} on {args.bus} ({'lockstep' if args.lockstep else 'real time, 35 ms'})",
          file=sys.stderr, flush=True)
    try:
        summary = runtime.run(rt_priority=args.rt_priority, cpus=args.cpu)
    finally:
        bus.shutdown()
    emit_summary(summary, args.summary)
    return 1 if summary["stop_reason"] or bus.down else 0
