"""Actuator-side safety gate, in the spirit of panda's safety modes.

A command reaches the actuators only when it arrived E2E-valid (the shared receiver
checked CRC, counter, DLC and ranges), is fresh, and stays within the absolute and
rate limits of dbc.limits (with the gate's margin on top, so that what the NMPC
considers feasible is never blocked). With no valid command for
GATE_COMMAND_TIMEOUT_CYCLES ECU cycles the brakes release with a ramp and the steering
holds its last applied angle. Every rejection is counted by kind.

Time is the plant's own: the rate limits use the time between the receptions the gate
accepted (at most the timeout), never the cycle number in the frame, which only orders
frames. A forward jump of the cycle number is allowed; GATE_RESYNC_REJECTIONS frames in a
row refused as out of order that follow each other (a sender with a consistent stream)
make the gate follow that stream, so one stray frame cannot lock the ECU out. After a
release, commands may ramp from the brake torques the plant actually applied lately
(`note_applied`) plus dbc.limits.BRAKE_REMEET_GAP_NM: an ECU that sees VEH_BRAKE that far below
what it sent starts its own rate limits from VEH_BRAKE, one that does not is within the gap.

Under a conflict (the receiver saw a second sender on the command frames, dbc.integrity) the gate
keeps following the stream it trusted: only a command that continues the trusted chain of cycles
(1 to GATE_COMMAND_TIMEOUT_CYCLES ahead of its last cycle) is applied; a forward jump and the resync
rule above are suspended (a forged stream that runs ahead must not win), the rest is refused as
`conflict`. A chain begun by a forward jump or a resync becomes the trusted one only after
GATE_TRUST_COMMANDS commands that follow each other with no conflict: a replay that got in first,
just before the conflict showed, is not trusted (the gate then times out and releases instead).
"""

from collections import Counter, deque

from dbc.limits import (
    BRAKE_REMEET_GAP_NM,
    BRAKE_TORQUE_MAX_NM,
    BRAKE_TORQUE_RATE_MAX_NMPS,
    ECU_CYCLE_S,
    GATE_ANGLE_MARGIN_RAD,
    GATE_BRAKE_RELEASE_NMPS,
    GATE_COMMAND_TIMEOUT_CYCLES,
    GATE_RATE_MARGIN,
    ROAD_WHEEL_ANGLE_MAX_RAD,
    ROAD_WHEEL_RATE_MAX_RADPS,
)
from dbc.messages import Command

GATE_REJECT_KINDS = ("angle_limit", "angle_rate", "brake_limit", "brake_rate", "stale", "out_of_order", "conflict")
GATE_RESYNC_REJECTIONS = 3       # consecutive out-of-order frames of one consistent stream before following it
GATE_APPLIED_KEEP = 8            # published brake samples kept (80 ms at 10 ms): the span of an ECU's VEH_BRAKE view
GATE_BRAKE_OFFSET_NM = 5.0       # quantisation allowance on the brake rate check
CYCLE_MODULO = 65536             # ecu_cycle signal
GATE_TRUST_COMMANDS = 10         # a chain after a jump is trusted after this many consecutive commands (350 ms), no conflict


def _follows(previous: int, cycle: int) -> bool:
    """`cycle` continues a stream whose last cycle was `previous` (up to the timeout's worth of losses)."""
    return 0 < (cycle - previous) % CYCLE_MODULO <= GATE_COMMAND_TIMEOUT_CYCLES


class SafetyGate:
    """Holds the applied command; `offer` a received command, `tick` to advance time."""

    def __init__(self):
        self.angle_rad = 0.0
        self.brake_nm = [0.0, 0.0, 0.0, 0.0]
        self.rejected = Counter({kind: 0 for kind in GATE_REJECT_KINDS})
        self.accepted = 0
        self.timeouts = 0            # transitions into the released state
        self.released = False        # True while no valid command for the timeout
        self.commands_allowed = False
        self.resyncs = 0             # times the gate followed a consistent stream it had refused
        self.release_times_s = []    # gate-clock instants of each release
        self._last_cycle = None
        self._last_valid_time_s = None
        self._last_rx_s = None       # reception time of the last accepted command
        self._stream = None          # (last cycle, count) of the run of out-of-order frames
        self._applied = deque(maxlen=GATE_APPLIED_KEEP)
        self._trusted = None         # last cycle of the trusted chain
        self._chain = 0              # consecutive commands of the current chain since a jump (no conflict)

    def note_applied(self, brake_nm) -> None:
        """The brake torques the plant applies (and publishes in VEH_BRAKE) now."""
        self._applied.append(tuple(brake_nm))

    def _ordered(self, cycle: int) -> bool:
        if self._last_cycle is None:
            return True
        delta = (cycle - self._last_cycle) % CYCLE_MODULO
        if 0 < delta <= CYCLE_MODULO // 2:
            self._stream = None
            return True
        run = self._stream
        count = run[1] + 1 if run is not None and (cycle - run[0]) % CYCLE_MODULO == 1 else 1
        self._stream = (cycle, count)
        if count >= GATE_RESYNC_REJECTIONS:       # this sender is consistent: follow it from here
            self._stream = None
            self.resyncs += 1
            return True
        return False

    def offer(self, command: Command, now_s: float, received_at_s: float | None = None, conflict: bool = False) -> bool:
        """Apply `command` if it passes every check. `now_s` and `received_at_s` are on the
        plant's clock (wall clock in real time, simulation time in lockstep). `conflict`: a second
        sender is at work on the command frames (only the trusted stream's next cycles pass)."""
        timeout_s = GATE_COMMAND_TIMEOUT_CYCLES * ECU_CYCLE_S
        rx_s = now_s if received_at_s is None else received_at_s
        if now_s - rx_s > timeout_s:
            self.rejected["stale"] += 1
            return False
        if conflict:
            self._chain = 0
            if self._trusted is not None and not _follows(self._trusted, command.ecu_cycle):
                self.rejected["conflict"] += 1
                return False
        if not self._ordered(command.ecu_cycle):
            self.rejected["out_of_order"] += 1
            return False
        if abs(command.road_wheel_angle_cmd_rad) > ROAD_WHEEL_ANGLE_MAX_RAD + GATE_ANGLE_MARGIN_RAD:
            self.rejected["angle_limit"] += 1
            return False
        if any(t < 0 or t > tmax * 1.001 for t, tmax in zip(command.brake_torque_cmd_nm, BRAKE_TORQUE_MAX_NM)):
            self.rejected["brake_limit"] += 1
            return False
        # the time since the last accepted reception, on the plant's clock, at most the timeout;
        # one cycle for the first command and for the first after a release (a new start)
        dt = ECU_CYCLE_S if self._last_rx_s is None or self.released else min(max(rx_s - self._last_rx_s, 0.0), timeout_s)
        # rates are checked against what is applied now (the held angle, the ramped brakes),
        # so after a release a command must move on from the actuators' present values
        if abs(command.road_wheel_angle_cmd_rad - self.angle_rad) > ROAD_WHEEL_RATE_MAX_RADPS * dt * GATE_RATE_MARGIN + GATE_ANGLE_MARGIN_RAD / 10:
            self.rejected["angle_rate"] += 1
            return False
        base = self.brake_nm
        if self.released:      # ... which after a release are what the brakes still apply, plus what an ECU
            # that has not seen the release yet may believe (BRAKE_REMEET_GAP_NM)
            base = [max([b] + [a[i] for a in self._applied]) + BRAKE_REMEET_GAP_NM for i, b in enumerate(base)]
        # releasing is always allowed; applying is rate limited
        if any(t - t0 > rate * dt * GATE_RATE_MARGIN + GATE_BRAKE_OFFSET_NM for t, t0, rate in
               zip(command.brake_torque_cmd_nm, base, BRAKE_TORQUE_RATE_MAX_NMPS)):
            self.rejected["brake_rate"] += 1
            return False
        self.angle_rad = command.road_wheel_angle_cmd_rad
        self.brake_nm = list(command.brake_torque_cmd_nm)
        if self._trusted is None or _follows(self._trusted, command.ecu_cycle):
            self._trusted, self._chain = command.ecu_cycle, 0
        elif self._last_cycle is not None and _follows(self._last_cycle, command.ecu_cycle):
            self._chain += 1                               # a chain after a jump: trusted once it has lasted
            if self._chain >= GATE_TRUST_COMMANDS:
                self._trusted, self._chain = command.ecu_cycle, 0
        else:
            self._chain = 0
        self._last_cycle = command.ecu_cycle
        self._last_valid_time_s = now_s
        self._last_rx_s = rx_s
        self.commands_allowed = True
        self.released = False
        self.accepted += 1
        return True

    def release(self, now_s: float) -> None:
        """Into the safe state at once (the bus is gone): brakes ramp off, steering holds."""
        if not self.released:
            self.released = True
            self.timeouts += 1
            self.commands_allowed = False
            self.release_times_s.append(now_s)

    def tick(self, now_s: float, dt_s: float) -> None:
        """Advance the gate's clock: release the brakes after the command timeout."""
        if self._last_valid_time_s is None:
            return
        if now_s - self._last_valid_time_s > GATE_COMMAND_TIMEOUT_CYCLES * ECU_CYCLE_S:
            self.release(now_s)
        if self.released:
            step = GATE_BRAKE_RELEASE_NMPS * dt_s
            self.brake_nm = [max(0.0, t - step) for t in self.brake_nm]

    def stats(self) -> dict:
        return {"accepted": self.accepted, "rejected": dict(self.rejected), "rejected_total": sum(self.rejected.values()),
                "timeouts": self.timeouts, "released": self.released, "resyncs": self.resyncs,
                "release_times_s": [round(t, 6) for t in self.release_times_s[:100]]}
