"""The ECU's receive thread: every frame through the shared receiver, the latest
consistent vehicle-state snapshot and scenario kept for the scheduler.

A lost VEH_* frame does not void its sample: dbc.messages.SampleAssembler builds it from
the freshest frames, predicting the missing group from its previous frame over at most two
10 ms periods. A receive thread that dies sets `error` (the runtime goes to FAULT).

A track re-bases the road frame (VEH_TIME / SCN_BRAKE frame_seq, plant/track.py): a snapshot is
handed out only with the scenario announced for its own frame, never with another frame's.

Integrity (dbc.integrity): a state sample that does not follow the last one (position, yaw,
steering) is not used and counted; `conflict(now)` tells the runtime that a second sender is at
work on the VEH_* stream and its samples cannot be told apart from ours by plausibility
(dbc.integrity.ConflictJudge; the runtime then holds on its plan, and goes to FAULT after
dbc.integrity.CONFLICT_FAULT_S). Told apart, the ECU solves on the samples that follow its chain."""

import sys
import threading
import time

from dbc import integrity, messages, secoc
from dbc.codec import Receiver, load_contract
from dbc.process import FixedLog

SNAPSHOT_LOG = 4096          # snapshots kept in the log of the stop summary (40 s of 10 ms samples)


class InputMonitor:
    def __init__(self, bus, clock=time.monotonic, lockstep: bool = False):
        self.bus = bus
        self.clock = clock
        self.guard = integrity.StateGuard()       # plausibility and the conflict judge (dbc.integrity)
        self.receiver = Receiver(accept=messages.STATE_MESSAGES + messages.SCENARIO_MESSAGES
                                 + (messages.PLANT_STATUS_MESSAGE, messages.STATE_AUTH, messages.SCENARIO_AUTH,
                                    messages.PLANT_STATUS_AUTH), clock=clock,
                                 rhythm=() if lockstep else messages.STATE_MESSAGES, lockstep=lockstep,   # early VEH_* frames: an intruder
                                 on_payload_conflict=self.guard.judge.rival)
        # SecOC profile on: only frames of verified samples reach the receiver (and so the NMPC);
        # an unauthenticated or stale sample is a missing one (fallback / FAULT as for a lost sample)
        self.secure = secoc.process_input((messages.STATE_AUTH, messages.SCENARIO_AUTH, messages.PLANT_STATUS_AUTH))
        self.snapshot_log = FixedLog(SNAPSHOT_LOG, 4)   # [monotonic rx time, plant_step, x, y] of the snapshots taken (hil attack), bounded
        period_s = load_contract().spec("VEH_TIME").cycle_time_s
        self._states = messages.tolerant_state_assembler(period_s, wall_clock=not lockstep)
        self._scenarios = messages.scenario_assembler()
        self._lock = threading.Lock()
        self._new_state = threading.Condition(self._lock)
        self.state = None            # latest VehicleState
        self.state_rx_s = None       # monotonic time its last frame arrived
        self.scenario = None         # latest ScenarioInfo
        self._by_frame = {}          # frame_seq -> latest ScenarioInfo announced in that frame
        self._frame = None           # frame_seq of the latest snapshot
        self.snapshots = 0
        self.plant_state = None      # PLANT_STATUS (dbc.messages.PLANT_STATES); ENDED: the scenario is over
        self.error = None            # why the receive thread ended, if it did on its own
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="ecu-rx", daemon=True)

    def start(self):
        self._thread.start()

    def stop(self):
        self._stop = True
        self._thread.join(1.0)

    def _run(self):
        try:
            self._receive()
        except Exception as exc:        # the thread must not die silently: the runtime sees `error`
            if not self._stop:
                self.error = f"receive thread died: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                print(f"ecu: {self.error}", file=sys.stderr, flush=True)
        with self._new_state:
            self._new_state.notify_all()

    def _receive(self):
        secoc.receive_loop(self.bus, self.secure, self._receive_frame, lambda: self._stop, self.clock)

    def _receive_frame(self, frame, now):
        accepted = self.receiver.feed(frame, now=now)
        if accepted is None:
            return
        name, values, counter = accepted
        if name == messages.PLANT_STATUS_MESSAGE:
            with self._new_state:
                self.plant_state = messages.PLANT_STATES[min(int(values["plant_state"]), len(messages.PLANT_STATES) - 1)]
                self._new_state.notify_all()     # a lockstep ECU waiting for a sample learns of the end at once
            return
        if name in messages.STATE_MESSAGES:
            self.guard.frame(name, counter)
        state = self._states.feed(name, values, counter, now)
        if state is not None:
            contested = (self.receiver.conflict(now, messages.STATE_MESSAGES) is not None
                         or self.receiver.intruders.active(now, messages.STATE_MESSAGES) is not None)
            if not self.guard.sample(state, now, contested):
                return                       # an implausible jump: counted, not used
        if state is not None:
            with self._new_state:
                if state.frame_seq != self._frame:     # a re-base: the other frames' scenarios are history
                    self._frame = state.frame_seq
                    self._by_frame = {f: sc for f, sc in self._by_frame.items() if f == state.frame_seq}
                self.state, self.state_rx_s = state, now
                self.snapshots += 1
                self._new_state.notify_all()
            self.snapshot_log.append([round(now, 6), state.plant_step, state.x_m, state.y_m])
            return
        scenario = self._scenarios.feed(name, values, counter)
        if scenario is not None:
            with self._lock:
                self.scenario = scenario
                self._by_frame[scenario.frame_seq] = scenario

    def _scenario_of_state(self):
        """The scenario of the latest snapshot's frame (None until it has been announced)."""
        return self._by_frame.get(self.state.frame_seq) if self.state is not None else self.scenario

    def latest(self):
        """(state, state_rx_s, scenario) as one consistent read."""
        with self._lock:
            return self.state, self.state_rx_s, self._scenario_of_state()

    def wait_new_state(self, after_snapshot: int, timeout_s: float):
        """Lockstep: block until snapshot number `after_snapshot` + 1 (or later) has arrived.
        Returns (state, snapshot number, scenario); state None on timeout."""
        deadline = self.clock() + timeout_s
        with self._new_state:
            while self.snapshots <= after_snapshot:
                remaining = deadline - self.clock()
                if remaining <= 0 or self._stop or self.error:
                    return None, self.snapshots, self._scenario_of_state()
                self._new_state.wait(remaining)
            return self.state, self.snapshots, self._scenario_of_state()

    def conflict(self, now: float):
        """(duration_s, cause) of a conflict on the state stream still active at `now` that plausibility
        does not tell apart (dbc.integrity.ConflictJudge), or None."""
        return self.guard.judge.unresolved(self.receiver.conflict(now, messages.STATE_MESSAGES), now)

    def assembly_stats(self) -> dict:
        """The sample assembler's counts; with the SecOC profile its verification counts; the snapshot log."""
        return {**self._states.stats(), **self.guard.stats(),
                "secoc": self.secure.stats() if self.secure is not None else None, "snapshot_log": self.snapshot_log.tolist()}

    @property
    def rejected_frames(self) -> int:
        return self.receiver.rejected_total
