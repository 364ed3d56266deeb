"""The ECU's receive thread: every frame through the shared receiver, the latest
consistent vehicle-state snapshot and scenario kept for the scheduler."""

import threading
import time

from dbc import messages
from dbc.codec import Receiver


class InputMonitor:
    def __init__(self, bus, clock=time.monotonic):
        self.bus = bus
        self.clock = clock
        self.receiver = Receiver(accept=messages.STATE_MESSAGES + messages.SCENARIO_MESSAGES, clock=clock)
        self._states = messages.state_assembler()
        self._scenarios = messages.scenario_assembler()
        self._lock = threading.Lock()
        self._new_state = threading.Condition(self._lock)
        self.state = None            # latest VehicleState
        self.state_rx_s = None       # monotonic time its last frame arrived
        self.scenario = None         # latest ScenarioInfo
        self.snapshots = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="ecu-rx", daemon=True)

    def start(self):
        self._thread.start()

    def stop(self):
        self._stop = True
        self._thread.join(1.0)

    def _run(self):
        recv, feed = self.bus.recv, self.receiver.feed
        while not self._stop:
            try:
                frame = recv(0.1)
            except Exception:
                if self._stop:
                    return
                raise
            if frame is None:
                continue
            now = self.clock()
            accepted = feed(frame, now=now)
            if accepted is None:
                continue
            name, values, counter = accepted
            state = self._states.feed(name, values, counter)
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
                if remaining <= 0 or self._stop:
                    return None, self.snapshots, self.scenario
                self._new_state.wait(remaining)
            return self.state, self.snapshots, self.scenario

    @property
    def rejected_frames(self) -> int:
        return self.receiver.rejected_total
