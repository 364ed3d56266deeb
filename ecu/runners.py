"""The two ways ecu run drives EcuRuntime.step (ecu/runtime.py, whose docstring draws the cycle):
RealTimeRunner on the wall clock, with the RTI preparation and the speculative feedback ahead of
each tick; LockstepRunner on the plant's samples, deterministic. docs/timing.md."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from ecu.scheduler import CycleClock, sleep_until
from ecu.worker import Outcome

if TYPE_CHECKING:
    from ecu.runtime import EcuRuntime

LOCKSTEP_IDLE_EXIT_S = 10.0      # lockstep: stop when the plant has been silent this long


class RealTimeRunner:
    """Cycles on the wall clock: cycle k begins with the work ahead of its tick."""
    judges_time = True               # input age, overruns, send slot and deadline, a silent plant

    def __init__(self, ecu: EcuRuntime):
        self.ecu = ecu

    def run(self):
        ecu = self.ecu
        clock = CycleClock(ecu.period_s)
        clock.start()
        while ecu.running() and self.cycle(clock):
            pass

    def cycle(self, clock: CycleClock) -> bool:
        """One cycle from 4.5 ms before its tick to its counters; False when the run ends."""
        ecu = self.ecu
        self.ahead(clock.t0 + clock.k * ecu.period_s)
        tick = clock.wait_next()
        if ecu.plant_ended():        # before the cycle: one after the plant's end would only see stale inputs
            return False
        ecu.counters.skipped_slots += tick.skipped
        ecu.step(tick.k, tick.tick_s, tick.lateness_s)
        if ecu.check_stop(tick.tick_s):
            return False
        ecu.gc_in_slack(tick.k, clock.t0 + clock.k * ecu.period_s)
        return True

    def ahead(self, tick_s: float):
        """Before the tick: the preparation phase on the latest snapshot, then the speculative
        feedback (Controller.prefetch, Controller.speculate)."""
        ecu = self.ecu
        if ecu.prefetch_lead_s <= 0:
            return
        sleep_until(tick_s - ecu.prefetch_lead_s)
        state, _, scenario = ecu.inputs.latest()
        if state is not None and scenario is not None and not ecu.need_reset:
            ecu.worker.prefetch(state, scenario, ecu.rate_start(state, False), warm_qp=ecu.speculate_lead_s <= 0)
        if ecu.speculate_lead_s > 0:
            sleep_until(tick_s - ecu.speculate_lead_s)
            self.speculate_until(tick_s - ecu.respeculate_stop_s)

    def speculate_until(self, stop_s: float):
        """The feedback phase ahead of the tick on the latest snapshot, and again on each newer
        one that comes in before `stop_s`: it then starts when the data is there rather than at
        the tick, and the tick keeps its answer (Controller.speculate). Measured with `hil
        timing-bench`, 10 interleaved runs each: with the re-runs 10/10 runs met both p99
        targets (the tick kept 86 % of the answers, median), without them 8/10 and 7/10 (88 %,
        but 48 % in the worst run)."""
        ecu = self.ecu
        seen = ecu.inputs.snapshots
        state, _, scenario = ecu.inputs.latest()
        while True:
            if state is not None and scenario is not None and not ecu.need_reset:
                ecu.worker.speculate(state, scenario, ecu.rate_start(state, False))
            remaining = stop_s - time.monotonic()
            if remaining <= 0:
                return
            state, seen, scenario = ecu.inputs.wait_new_state(seen, remaining)
            if state is None:
                return

    def solve(self, k: int, tick_s: float, job) -> Outcome | None:
        """The feedback in the solver thread, which sends a feasible command itself through the
        output slot; waited for until the send deadline, then the slot closes: from then on only
        the fallback. None: no outcome in time (a deadline miss)."""
        ecu = self.ecu
        ecu.slot.open(k, tick_s + ecu.send_slot_s)
        outcome = ecu.worker.wait(k, tick_s + ecu.send_deadline_s) if ecu.worker.post(k, *job) else None
        if ecu.slot.close(k) and outcome is None:
            # sent just as the deadline came: the plan follows within microseconds
            outcome = ecu.worker.wait(k, tick_s + ecu.period_s - ecu.prefetch_lead_s)
        return outcome

    def send_slot_at(self, tick_s: float) -> float:
        return tick_s + self.ecu.send_slot_s


class LockstepRunner:
    """A cycle per new plant sample, with the plant's simulation time as the tick; the solve runs
    in this thread, so a run is deterministic."""
    judges_time = False

    def __init__(self, ecu: EcuRuntime):
        self.ecu = ecu

    def run(self):
        """A re-announced sample (same plant_step, sent while the plant waits for its first
        command) is used only while no command has gone out for it."""
        ecu = self.ecu
        seen, commanded_step, k = 0, None, 0
        idle_since = time.monotonic()
        while ecu.running():
            state, seen, _ = ecu.inputs.wait_new_state(seen, 0.5)
            if state is not None and (commanded_step is None or state.plant_step > commanded_step):
                idle_since = time.monotonic()
                ecu.step(k, state.sim_time_s, 0.0)
                if ecu.had_valid_inputs:
                    # k counts the commanded samples: an INIT cycle (a sample that came before the
                    # scenario, when the ECU joined after the plant's first announcement) does not
                    # shift the cycle numbers, so the commands are the same whoever started first
                    commanded_step = state.plant_step
                    k += 1
                ecu.gc_in_slack(k, float("inf"))
            # after the cycle: the plant's last sample is answered even when its ENDED is already
            # here (the trace of a lockstep run does not depend on which frame arrived first)
            if ecu.check_stop(time.monotonic()):
                break
            if state is None and ecu.had_valid_inputs and time.monotonic() - idle_since > LOCKSTEP_IDLE_EXIT_S:
                break

    def solve(self, k: int, tick_s: float, job) -> Outcome:
        return self.ecu.worker.solve_now(k, *job)

    def send_slot_at(self, tick_s: float) -> None:
        return None                  # at once
