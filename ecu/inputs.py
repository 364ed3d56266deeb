"""The ECU's receive thread: every frame through the shared receiver, the latest
consistent vehicle-state snapshot and scenario kept for the scheduler.

A lost VEH_* frame does not void its sample: dbc.messages.SampleAssembler builds it from
the freshest frames, predicting the missing group from its previous frame over at most two
10 ms periods. A receive thread that dies sets `error` (the runtime goes to FAULT)."""

import sys
import threading
import time

from dbc import messages
from dbc.codec import Receiver, load_contract


class InputMonitor:
    def __init__(self, bus, clock=time.monotonic, lockstep: bool = False):
        self.bus = bus
        self.clock = clock
        self.receiver = Receiver(accept=messages.STATE_MESSAGES + messages.SCENARIO_MESSAGES
                                 + (messages.PLANT_STATUS_MESSAGE,), clock=clock)
        period_s = load_contract().spec("VEH_TIME").cycle_time_s
        self._states = messages.tolerant_state_assembler(period_s, wall_clock=not lockstep)
        self._scenarios = messages.scenario_assembler()
        self._lock = threading.Lock()
        self._new_state = threading.Condition(self._lock)
        self.state = None            # latest VehicleState
        self.state_rx_s = None       # monotonic time its last frame arrived
        self.scenario = None         # latest ScenarioInfo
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
        recv, feed = self.bus.recv, self.receiver.feed
        while not self._stop:
            frame = recv(0.1)
            if frame is None:
                continue
            now = self.clock()
            accepted = feed(frame, now=now)
            if accepted is None:
                continue
            name, values, counter = accepted
            if name == messages.PLANT_STATUS_MESSAGE:
                with self._new_state:
                    self.plant_state = messages.PLANT_STATES[min(int(values["plant_state"]), len(messages.PLANT_STATES) - 1)]
                    self._new_state.notify_all()     # a lockstep ECU waiting for a sample learns of the end at once
                continue
            state = self._states.feed(name, values, counter, now)
            if state is not None:
                with self._new_state:
                    self.state, self.state_rx_s = state, now
                    self.snapshots += 1
                    self._new_state.notify_all()
                continue
            scenario = self._scenarios.feed(name, values, counter)
            if scenario is not None:
                with self._lock:
                    self.scenario = scenario

    def latest(self):
        """(state, state_rx_s, scenario) as one consistent read."""
        with self._lock:
            return self.state, self.state_rx_s, self.scenario

    def wait_new_state(self, after_snapshot: int, timeout_s: float):
        """Lockstep: block until snapshot number `after_snapshot` + 1 (or later) has arrived.
        Returns (state, snapshot number, scenario); state None on timeout."""
        deadline = self.clock() + timeout_s
        with self._new_state:
            while self.snapshots <= after_snapshot:
                remaining = deadline - self.clock()
                if remaining <= 0 or self._stop or self.error:
                    return None, self.snapshots, self.scenario
                self._new_state.wait(remaining)
            return self.state, self.snapshots, self.scenario

    def assembly_stats(self) -> dict:
        return self._states.stats()

    @property
    def rejected_frames(self) -> int:
        return self.receiver.rejected_total
