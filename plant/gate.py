"""Actuator-side safety gate, in the spirit of panda's safety modes.

A command reaches the actuators only when it arrived E2E-valid (the shared receiver
checked CRC, counter, DLC and ranges), is fresh, and stays within the absolute and
rate limits of dbc.limits (with the gate's margin on top, so that what the NMPC
considers feasible is never blocked). With no valid command for
GATE_COMMAND_TIMEOUT_CYCLES ECU cycles the brakes release with a ramp and the steering
holds its last applied angle. Every rejection is counted by kind.
"""

from collections import Counter

from dbc.limits import (BRAKE_TORQUE_MAX_NM, BRAKE_TORQUE_RATE_MAX_NMPS, ECU_CYCLE_S, GATE_ANGLE_MARGIN_RAD,
                        GATE_BRAKE_RELEASE_NMPS, GATE_COMMAND_TIMEOUT_CYCLES, GATE_RATE_MARGIN,
                        ROAD_WHEEL_ANGLE_MAX_RAD, ROAD_WHEEL_RATE_MAX_RADPS)
from dbc.messages import Command

GATE_REJECT_KINDS = ("angle_limit", "angle_rate", "brake_limit", "brake_rate", "stale", "out_of_order")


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
        self._last_cycle = None
        self._last_valid_time_s = None

    def offer(self, command: Command, now_s: float, received_at_s: float | None = None) -> bool:
        """Apply `command` if it passes every check. `now_s` and `received_at_s` are on the
        plant's clock (wall clock in real time, simulation time in lockstep)."""
        if received_at_s is not None and now_s - received_at_s > GATE_COMMAND_TIMEOUT_CYCLES * ECU_CYCLE_S:
            self.rejected["stale"] += 1
            return False
        cycles = 1
        if self._last_cycle is not None:
            cycles = (command.ecu_cycle - self._last_cycle) % 65536
            if cycles == 0 or cycles > 32768:
                self.rejected["out_of_order"] += 1
                return False
        if abs(command.road_wheel_angle_cmd_rad) > ROAD_WHEEL_ANGLE_MAX_RAD + GATE_ANGLE_MARGIN_RAD:
            self.rejected["angle_limit"] += 1
            return False
        if any(t < 0 or t > tmax * 1.001 for t, tmax in zip(command.brake_torque_cmd_nm, BRAKE_TORQUE_MAX_NM)):
            self.rejected["brake_limit"] += 1
            return False
        dt = min(cycles, GATE_COMMAND_TIMEOUT_CYCLES) * ECU_CYCLE_S
        # rates are checked against what is applied now (the held angle, the ramped brakes),
        # so after a release a command must move on from the actuators' present values
        if abs(command.road_wheel_angle_cmd_rad - self.angle_rad) > ROAD_WHEEL_RATE_MAX_RADPS * dt * GATE_RATE_MARGIN + GATE_ANGLE_MARGIN_RAD / 10:
            self.rejected["angle_rate"] += 1
            return False
        # releasing is always allowed; applying is rate limited
        if any(t - t0 > rate * dt * GATE_RATE_MARGIN + 5.0 for t, t0, rate in
               zip(command.brake_torque_cmd_nm, self.brake_nm, BRAKE_TORQUE_RATE_MAX_NMPS)):
            self.rejected["brake_rate"] += 1
            return False
        self.angle_rad = command.road_wheel_angle_cmd_rad
        self.brake_nm = list(command.brake_torque_cmd_nm)
        self._last_cycle = command.ecu_cycle
        self._last_valid_time_s = now_s
        self.commands_allowed = True
        self.released = False
        self.accepted += 1
        return True

    def tick(self, now_s: float, dt_s: float) -> None:
        """Advance the gate's clock: release the brakes after the command timeout."""
        if self._last_valid_time_s is None:
            return
        if now_s - self._last_valid_time_s > GATE_COMMAND_TIMEOUT_CYCLES * ECU_CYCLE_S:
            if not self.released:
                self.released = True
                self.timeouts += 1
                self.commands_allowed = False
            step = GATE_BRAKE_RELEASE_NMPS * dt_s
            self.brake_nm = [max(0.0, t - step) for t in self.brake_nm]

    def stats(self) -> dict:
        return {"accepted": self.accepted, "rejected": dict(self.rejected), "rejected_total": sum(self.rejected.values()),
                "timeouts": self.timeouts, "released": self.released}
