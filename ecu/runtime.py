"""`ecu run`: the NMPC as an ECU runs it, on the bus, in a strict 35 ms cycle (docs/timing.md).

One cycle k in real time (ecu/runners.py RealTimeRunner.cycle), tick_k = t0 + k * 35 ms on CLOCK_MONOTONIC:

  tick - 4.5 ms  ahead     prefetch: x_0, p and the linearisation on the   RealTimeRunner.ahead, ecu/worker.py,
                           latest snapshot; from tick - 2 ms speculate:    ecu/controller.py (prefetch, speculate)
                           the feedback on it, again on each newer one
                           until tick - 1 ms, kept if the tick uses it
  tick           tick      absolute deadline; overruns, skipped slots      ecu/scheduler.py (CycleClock)
                 snapshot  latest consistent valid state and scenario,     EcuRuntime._snapshot, ecu/inputs.py
                           its age, bus faults; stale -> FAULT (the safe
                           command), none seen yet -> INIT
                 solve     open the output slot, post the feedback to the  RealTimeRunner.solve, ecu/worker.py,
                           solver thread, wait for it until the deadline   ecu/controller.py (solve_c, finish)
  tick + 1.8 ms  command   the solver thread sends a feasible command at   ecu/output.py (OutputSlot.deliver)
                           the send slot, or at once when later (ACTIVE)
  tick + 10 ms   deadline  close the slot; late -> deadline miss, refused  EcuRuntime._judge, EcuRuntime._command
                           -> solver failure: the next step of the last
                           feasible plan leaves instead (FALLBACK)
                 counters  Counters, History, ECU_STATUS, ECU_COUNTERS,    ecu/telemetry.py, EcuRuntime.gc_in_slack
                           ECU_TIMING, ECU_REF; then GC in the slack

Lockstep (ecu/runners.py LockstepRunner): the tick is a new plant sample, with its simulation time; the
solve runs in the scheduler thread (deterministic), no deadline, input age or overrun is
judged, and the command leaves as soon as it is ready. Both runners share EcuRuntime.step,
everything from the snapshot to the counters.

Faults from outside: a bus that is down or a receive thread that died is FAULT like stale
inputs; a bus given up on (dbc.bus.ResilientBus) or a plant silent for PLANT_GONE_EXIT_S ends
the run with a summary and `stop_reason`; the plant's PLANT_STATUS ENDED ends it cleanly. When
the brakes actually applied (VEH_BRAKE) have fallen well below what was sent (the gate released
them after lost commands) or after FAULT, the brake rate limits start from the applied torques,
so the ECU and the gate meet again.
"""

import gc
import sys
import time

import numpy as np

from dbc import integrity, messages, realtime
from dbc.codec import Packer
from dbc.idle_poll import IdlePoller
from dbc.limits import BRAKE_REMEET_GAP_NM, ECU_CYCLE_S, GATE_BRAKE_RELEASE_NMPS
from dbc.messages import BusSolverStatus, EcuMode
from dbc.realtime import RT_PRIORITY_ECU
from ecu import telemetry
from ecu.health import HealthSeries
from ecu.inputs import InputMonitor
from ecu.output import FrameWriter, OutputSlot
from ecu.runners import LockstepRunner, RealTimeRunner
from ecu.worker import Injection, Outcome, SolverWorker

SEND_DEADLINE_S = 0.010          # a new solution must be ready 10 ms after the tick, else fallback
SEND_SLOT_S = 0.0016             # commands ready earlier leave at tick + 1.6 ms (a fixed output instant). It has to cover a
                                 # speculation miss, the feedback at the tick. Timing-bench runs with the all-box QP: slot 1.8 /
                                 # 2.15 / 2.2 / 2.5 ms gave latency p99 2.11-2.16 / 2.32 / 2.47-2.52 / 2.68 ms, period p99 dev
                                 # 0.36-0.50 / - / 0.25-0.38 / 0.26 ms. The real-box QP (ecu/codegen_patch.py patch 7) took
                                 # 0.06 / 0.08 / 0.12 ms off the feedback's p50 / p90 / p99 (hil solver-bench replay, min of 5
                                 # per step, 657 steps of three scenarios, both libraries interleaved: 0.569 -> 0.508,
                                 # 0.807 -> 0.729, 1.057 -> 0.932 ms), so 1.8 ms now has about the margin ~1.9 ms had
                                 # (not yet measured with hil timing-bench). With mu0 30 (4 IPM iterations median), quiet,
                                 # hil timing-bench --runs 5: slot 1.8 / 1.6 ms gave latency p99 median 2.088 / 1.884 ms
                                 # (worst 2.13 / 2.12), period p99 dev 0.286 / 0.309 ms, 0 misses, 99 % speculation hits
PREFETCH_LEAD_S = 0.0045         # the RTI preparation phase this long before the tick (0: off, both phases after it)
SPECULATE_LEAD_S = 0.002         # the feedback phase ahead on the latest snapshot, kept if still the latest at the tick (0: off)
RESPECULATE_STOP_S = 0.001       # ... and again on each newer snapshot until this long before the tick (then wait_next's spin)
STATE_STALE_S = 0.030            # 3 periods of the 10 ms state frames: older ones are not solved on ...
STATE_HOLD_S = 0.070             # ... but bridged by the last feasible plan up to this age (two cycles), then FAULT
LATE_START_S = 0.001             # a wake-up later than this after the tick is an overrun
FAULT_BRAKE_RELEASE_NMPS = GATE_BRAKE_RELEASE_NMPS
GC_SLACK_S = 0.020               # young-generation collection only with this much slack left in the cycle
GC_EVERY_CYCLES = 20
PLANT_GONE_EXIT_S = 5.0          # real time: stop (summary, rc 1) when the plant has been silent this long (model s)
RSS_EVERY_CYCLES = 250           # resident-memory sample for the summary (memory must not grow)
MODE_CHANGES_KEPT = 4096         # mode changes and RSS samples kept for the summary (bounded over any run length)


class EcuRuntime:
    """The ECU's state across cycles, and the one cycle step (step) both runners share."""

    def __init__(self, bus, controller, lockstep=False, injection=None, send_deadline_s=SEND_DEADLINE_S, send_slot_s=SEND_SLOT_S,
                 prefetch_lead_s=PREFETCH_LEAD_S, speculate_lead_s=SPECULATE_LEAD_S,
                 stale_s=STATE_STALE_S, max_cycles=None, time_dilation=1.0, stay_after_end=False,
                 first_cycle=0, counter_start=0):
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
        self.inputs = InputMonitor(bus, lockstep=lockstep)
        self.packer = Packer()
        self.writer = FrameWriter(bus)          # the scheduler's and the solver thread's frames
        self.slot = OutputSlot(self.writer, self._command_frames)
        self.worker = SolverWorker(controller, injection or Injection(), deliver=self.slot.deliver)
        self.runner = LockstepRunner(self) if lockstep else RealTimeRunner(self)
        self.counters = telemetry.Counters()
        self.history = telemetry.History()
        self.health = HealthSeries(bus, time_dilation)   # per-minute series (ecu.health)
        self.first_cycle = first_cycle       # bus cycle number of cycle 0, and ...
        self.counter_start = counter_start   # ... the ECU_COUNTERS start: test hooks for the rollovers (wrap test)
        self.frame_seq = None                # local road frame of the last state used (a track re-bases it)
        self.mode = EcuMode.INIT
        self.stop_requested = False
        self.plan = None                 # (N, 5) commands of the last feasible plan
        self.plan_k = None               # cycle at which that plan's solve started
        self.sent_angle = 0.0
        self.sent_brake = np.zeros(4)
        self.had_valid_inputs = False
        self.need_reset = True
        self.rt_notes = {}
        self.rss = []
        self.last_outcome = None
        self.errors = []
        self.stop_reason = None          # why the run ended on its own (None: signal, cycle count or lockstep end)
        self.scenario_ended = False      # the plant announced the end (PLANT_STATUS ENDED): a clean end
        self.stay_after_end = stay_after_end
        self.fault_cause = None          # the latest reason for FAULT other than stale inputs
        self.remeets = 0                 # cycles whose rate limits started from VEH_BRAKE

    # --- one cycle, after its tick: snapshot, mode, command, counters ---------------------------
    def step(self, k: int, tick_s: float, lateness_s: float) -> None:
        c, timed = self.counters, self.runner.judges_time
        c.cycles += 1
        c.max_lateness_s = max(c.max_lateness_s, lateness_s)
        if timed and lateness_s > self.late_start_s:
            c.overruns += 1
        state, scenario, input_age, fresh = self._snapshot(tick_s)
        hold, cause = self._degraded(fresh, input_age, self._bus_fault())
        if cause:
            fresh, self.fault_cause = False, cause
        if fresh and state.frame_seq != self.frame_seq:       # a re-base (a track's next local frame): cold start
            self.need_reset, self.frame_seq = True, state.frame_seq
        outcome, status, command = None, BusSolverStatus.NOT_RUN, None
        if hold:                                              # on the last feasible plan, no solve (docs/timing.md §3)
            c.held_cycles[hold] += 1
            c.fallback_cycles += 1
            self._set_mode(EcuMode.FALLBACK, k)
            command = self._fallback_command(k)
        elif not fresh:
            if self.had_valid_inputs:                         # inputs lost: FAULT, the safe command
                c.stale_input_cycles += 1
                c.fault_cycles += 1
                self._set_mode(EcuMode.FAULT, k)
                self.need_reset = True
                command = self._safe_command()
            else:
                c.init_cycles += 1                            # none yet: INIT, no command
        else:
            self.had_valid_inputs = True
            reset, self.need_reset = self.need_reset, False
            issued = self.rate_start(state, reset)
            if not np.array_equal(issued, self.sent_brake):
                self.remeets += 1
            outcome = self.runner.solve(k, tick_s, (state, scenario, reset, issued))
            status, command = self._judge(k, outcome)
        sent_s = self._command(k, tick_s, command, outcome)
        latency = sent_s - tick_s if timed and command is not None else 0.0
        self.last_outcome = outcome
        self.writer.write(telemetry.telemetry_frames(
            self.packer, k + self.first_cycle, self.mode, status, outcome.result if outcome is not None else None, c,
            self.inputs.rejected_frames, latency, input_age, lateness_s, scenario, state, counter_start=self.counter_start))
        self.history.add(tick_s=tick_s, lateness_s=lateness_s, latency_s=latency if command is not None else np.nan,
                         input_age_s=input_age if fresh else np.nan, mode=self.mode, sent_s=sent_s,
                         # where the latency goes: tick -> worker start, worker start -> command ready
                         # (Python + C), ready -> frames sent (packing, the wait for the slot, the write)
                         to_worker_s=outcome.started_s - tick_s if outcome is not None and timed else np.nan,
                         worker_s=outcome.ready_s - outcome.started_s if outcome is not None else np.nan,
                         to_send_s=sent_s - outcome.ready_s if outcome is not None and timed else np.nan)
        self.health.record(tick_s, sent_s, latency if command is not None else np.nan,
                           outcome.result.solve_time_s if outcome is not None and outcome.result is not None else np.nan, c)

    def _snapshot(self, tick_s: float):
        """The latest consistent state and scenario, the state's age at the tick (real time) and
        whether they may be used: both there, fresh enough, no bus fault."""
        state, state_rx, scenario = self.inputs.latest()
        if self.runner.judges_time:
            input_age = tick_s - state_rx if state_rx is not None else float("inf")
            fresh = state is not None and scenario is not None and input_age <= self.stale_s
        else:
            input_age = 0.0
            fresh = state is not None and scenario is not None
        bus_fault = self._bus_fault()
        if bus_fault:
            fresh = False
            if bus_fault != self.fault_cause and self.had_valid_inputs:
                self.fault_cause = bus_fault
        return state, scenario, input_age, fresh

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

    def _judge(self, k: int, outcome: Outcome | None):
        """The solve's outcome (None: late) -> the bus's solver status and the command: step 1
        of a new feasible plan (ACTIVE), else the next step of the last one (FALLBACK)."""
        c = self.counters
        command = None
        if outcome is None:
            c.deadline_misses += 1
            c.consecutive_misses += 1
            status = BusSolverStatus.TIMEOUT
        else:
            c.consecutive_misses = 0
            if outcome.injected_failure:
                status = BusSolverStatus.INJECTED_FAIL
            elif outcome.result is None:
                status = BusSolverStatus.NON_FINITE
                if len(self.errors) < 20:
                    self.errors.append(outcome.error)
            else:
                status = outcome.result.status.bus_status
            if outcome.plan is not None:
                self.plan, self.plan_k = outcome.plan, k
                command = (float(outcome.plan[0, 0]), outcome.plan[0, 1:].copy())
                self._set_mode(EcuMode.ACTIVE, k)
            else:
                c.solver_failures += 1
        c.consecutive_misses_max = max(c.consecutive_misses_max, c.consecutive_misses)
        if command is None:
            c.fallback_cycles += 1
            self._set_mode(EcuMode.FALLBACK, k)
            command = self._fallback_command(k)
        return status, command

    def _command(self, k: int, tick_s: float, command, outcome: Outcome | None) -> float:
        """The cycle's command on the bus; returns when it was handed over (nan: none). The solver
        thread has sent a solution itself; a fallback step or a FAULT command leaves at the same
        instant (no earlier, so a mode change does not jolt the rhythm; at once when past it)."""
        if command is None:
            return float("nan")
        angle, brake = command
        if outcome is not None and outcome.sent_s is not None:
            sent_s = outcome.sent_s
        else:
            sent_s = self.writer.write_at(self._command_frames(k, angle, brake), self.runner.send_slot_at(tick_s))
        self.sent_angle, self.sent_brake = angle, np.asarray(brake, float)
        return sent_s

    # --- helpers ------------------------------------------------------------------------------
    def _set_mode(self, mode: EcuMode, k: int):
        if mode != self.mode:
            if len(self.counters.mode_changes) < MODE_CHANGES_KEPT:
                self.counters.mode_changes.append((k, mode.name))
            self.mode = mode

    def _command_frames(self, k: int, angle: float, brake):
        return messages.transmitted_command_frames(self.packer, messages.Command(k + self.first_cycle, angle, tuple(float(b) for b in brake)))

    def rate_start(self, state, reset: bool):
        """Brake torques the next command's rate limits start from: what was sent, or the torques
        applied (VEH_BRAKE) where those are lower after a FAULT or a gate release."""
        if state is None:
            return self.sent_brake.copy()
        applied = np.asarray(state.brake_torque_nm, float)
        if reset or np.any(self.sent_brake - applied > BRAKE_REMEET_GAP_NM):
            return np.minimum(self.sent_brake, applied)
        return self.sent_brake.copy()

    def _fallback_command(self, k: int):
        if self.plan is None:
            return self._safe_command()
        j = min(k - self.plan_k, len(self.plan) - 1)       # plan row 0 is step 1
        row = self.plan[max(j, 0)]
        return float(row[0]), row[1:].copy()

    def _safe_command(self):
        release = FAULT_BRAKE_RELEASE_NMPS * ECU_CYCLE_S      # per cycle, in model time
        return self.sent_angle, np.maximum(self.sent_brake - release, 0.0)

    def _bus_fault(self) -> str | None:
        """Why the inputs cannot be trusted apart from their age: the bus down, the receive thread dead."""
        if getattr(self.bus, "down", False):
            return f"bus down ({self.bus.cause})"
        return self.inputs.error

    # --- the end of a run -----------------------------------------------------------------------
    def running(self) -> bool:
        return not self.stop_requested and (self.max_cycles is None or self.counters.cycles < self.max_cycles)

    def plant_ended(self) -> bool:
        """The plant has announced the end of its scenario (PLANT_STATUS ENDED): a clean end."""
        if self.inputs.plant_state == "ENDED" and not self.stay_after_end and self.had_valid_inputs:
            if not self.scenario_ended:
                print("ecu: the plant announced the end of the scenario; stopping", file=sys.stderr, flush=True)
            self.scenario_ended = True
        return self.scenario_ended

    def check_stop(self, now_s: float) -> bool:
        """The run ends on its own when the plant announces the end of the scenario (a clean end,
        unless stay_after_end), or with a stop_reason when the bus is given up or the plant has
        gone silent (real time)."""
        if self.plant_ended():
            return True
        if getattr(self.bus, "gave_up", False):
            self.stop_reason = f"bus {self.bus.spec} given up after {self.bus.give_up_s:.1f} s ({self.bus.cause})"
        elif self.runner.judges_time and self.had_valid_inputs and not getattr(self.bus, "down", False):
            _, state_rx, _ = self.inputs.latest()
            if state_rx is not None and now_s - state_rx > PLANT_GONE_EXIT_S * self.time_dilation:
                self.stop_reason = f"plant silent for more than {PLANT_GONE_EXIT_S:.1f} s"
        if self.stop_reason:
            print(f"ecu: stopping: {self.stop_reason}", file=sys.stderr, flush=True)
        return self.stop_reason is not None

    def gc_in_slack(self, k: int, next_tick_s: float):
        if k % GC_EVERY_CYCLES == 0 and next_tick_s - time.monotonic() > GC_SLACK_S:
            gc.collect(0)
        if k % RSS_EVERY_CYCLES == 0 and len(self.rss) < MODE_CHANGES_KEPT:
            self.rss.append(realtime.rss_bytes())

    def run(self, rt_priority=RT_PRIORITY_ECU, cpus=None, idle_poll=False) -> dict:
        """The cycle until a stop; idle_poll: keep the ECU's CPUs (`cpus`, or all it may use) from
        halting between cycles (dbc.idle_poll). The pollers start before SCHED_FIFO is taken, so
        that their start-up runs under SCHED_OTHER, not at the ECU's priority."""
        self.warm_up_solve_ms = round(self.controller.warm_up() * 1e3, 3)   # before the first cycle
        poller = IdlePoller(cpus) if idle_poll else None
        poll_note = poller.start() if poller else "off"
        self.inputs.start()
        self.rt_notes = realtime.apply_ecu(rt_priority if not self.lockstep else None, cpus)
        self.rt_notes["idle_poll"] = poll_note
        realtime.freeze_gc()
        self.rss.append(realtime.rss_bytes())
        t_wall, t_cpu = time.monotonic(), time.process_time()
        try:
            self.runner.run()
        finally:
            if poller:
                poller.stop()
            self.worker.stop()
            self.inputs.stop()
            gc.enable()
        self.rss.append(realtime.rss_bytes())
        return telemetry.summary(self, time.monotonic() - t_wall, time.process_time() - t_cpu)
