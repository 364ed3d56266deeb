"""Typed frames: dbc.contract dataclasses <-> the DBC's messages.

Frames of one sample (the six VEH_* frames of a plant step, the four SCN_* frames of
a scenario announcement, the two command frames of an ECU cycle) share one alive
counter value. GroupAssembler only emits a value when every frame of a group carries
the same counter, so a consumer never mixes two samples. SampleAssembler, for the
vehicle state and the commands, tolerates a lost frame: it keeps the latest frame of
each message with its sample age and stands in for a missing one from that (state:
dead reckoning of the pose, zero-order hold of the rest) over at most MAX_PREDICT_SAMPLES.
"""

import math
from dataclasses import dataclass
from enum import IntEnum

from dbc.codec import Packer
from dbc.contract import ScenarioInfo, VehicleState
from dbc.limits import WHEELS

STATE_MESSAGES = ("VEH_TIME", "VEH_DYN", "VEH_POSE", "VEH_STEER_ACC", "VEH_BRAKE", "VEH_WHEEL")
SCENARIO_MESSAGES = ("SCN_INFO", "SCN_REF", "SCN_LEAD", "SCN_BRAKE")
COMMAND_MESSAGES = ("ECU_BRAKE_CMD", "ECU_STEER_CMD")   # the steer frame completes a cycle's command
ECU_TELEMETRY_MESSAGES = ("ECU_STATUS", "ECU_COUNTERS", "ECU_TIMING", "ECU_REF")


class EcuMode(IntEnum):
    """ECU_STATUS.ecu_mode (the DBC's value table; docs/timing.md §3)."""
    INIT = 0
    ACTIVE = 1
    FALLBACK = 2
    FAULT = 3


class BusSolverStatus(IntEnum):
    """ECU_STATUS.solver_status (the DBC's value table); ecu.controller.SolveStatus maps onto it."""
    OK = 0
    MAX_ITER = 1
    QP_FAIL = 2
    NON_FINITE = 3
    INFEASIBLE = 4
    NOT_RUN = 5
    TIMEOUT = 6
    INJECTED_FAIL = 7


ECU_MODES = tuple(m.name for m in EcuMode)
SOLVER_STATUS = tuple(s.name for s in BusSolverStatus)
PLANT_STATUS_MESSAGE = "PLANT_STATUS"
PLANT_STATES = ("WAITING", "RUNNING", "ENDED")      # PLANT_STATUS.plant_state
PLANT_END_REPEATS = 3                                 # ENDED goes out this many times, 10 ms apart (one may be lost)
# SecOC-style authenticators (dbc/secoc.py), sent after their sample only with the profile on
COMMAND_AUTH, STATE_AUTH, SCENARIO_AUTH, PLANT_STATUS_AUTH = "ECU_CMD_AUTH", "VEH_AUTH", "SCN_AUTH", "PLANT_STATUS_AUTH"
AUTH_MESSAGES = (COMMAND_AUTH, STATE_AUTH, SCENARIO_AUTH, PLANT_STATUS_AUTH)


def _signed(packer: Packer, auth: str, frames: list, freshness: int | None) -> list:
    """The frames of one sample, followed by its authenticator when the packer signs."""
    if packer.signer is None:
        return frames
    return packer.signer.sign(auth, frames, freshness)


def plant_status_frame(packer: Packer, state: str):
    return packer.pack(PLANT_STATUS_MESSAGE, {"plant_state": PLANT_STATES.index(state)})


def plant_status_frames(packer: Packer, state: str) -> list:
    """PLANT_STATUS, and its authenticator with the profile on."""
    return _signed(packer, PLANT_STATUS_AUTH, [plant_status_frame(packer, state)], None)

_SCENARIO_SIGNALS = {   # ScenarioInfo field -> (message, signal)
    "scenario_id": ("SCN_INFO", "scenario_id"), "set_id": ("SCN_INFO", "set_id"),
    "speed_set_mps": ("SCN_INFO", "speed_set"), "mu_nominal": ("SCN_INFO", "mu_nominal"),
    "wind_speed_mps": ("SCN_INFO", "wind_speed"), "c2_mps2": ("SCN_INFO", "c2"),
    "ref_amplitude_m": ("SCN_REF", "ref_amplitude"), "ref_slope_per_m": ("SCN_REF", "ref_slope"),
    "ref_inflection_x_m": ("SCN_REF", "ref_inflection_x"), "trigger_x_m": ("SCN_REF", "trigger_x"),
    "lead_rear_x_m": ("SCN_LEAD", "lead_rear_x"), "lead_center_y_m": ("SCN_LEAD", "lead_center_y"),
    "lead_length_m": ("SCN_LEAD", "lead_length"), "lead_width_m": ("SCN_LEAD", "lead_width"),
    "duration_s": ("SCN_BRAKE", "duration"), "frame_seq": ("SCN_BRAKE", "frame_seq"),
    "prebrake_decel_mps2": ("SCN_BRAKE", "prebrake_decel"), "prebrake_start_x_m": ("SCN_BRAKE", "prebrake_start_x"),
}
_INT_FIELDS = ("scenario_id", "set_id", "frame_seq")
FRAME_MODULO = 16            # VEH_TIME / SCN_BRAKE frame_seq: 4 bits
MAX_PREDICT_SAMPLES = 2      # a missing frame is predicted from one at most this many samples (20 ms of state) older
LATE_FRAME_PERIODS = 4       # a frame behind the open sample is a late one only within this many periods
STALL_PERIODS = 4            # ... and a sample not yet built takes frames of its counter for 4 x that long


@dataclass(frozen=True)
class Command:
    """One ECU cycle's actuator command, as the plant receives it."""
    ecu_cycle: int
    road_wheel_angle_cmd_rad: float
    brake_torque_cmd_nm: tuple


def state_frames(packer: Packer, state: VehicleState, plant_dt_s: float, counter: int, freshness: int | None = None):
    """The six frames of one plant sample (values saturate at the signal ranges, like a sensor);
    `freshness`: the plant's full sample count (counter is its low 4 bits), for the authenticator."""
    tb, ws = state.brake_torque_nm, state.wheel_speed_radps
    groups = (
        ("VEH_TIME", {"plant_step": state.plant_step, "plant_dt": plant_dt_s, "frame_seq": state.frame_seq}),
        ("VEH_DYN", {"vx": state.vx_mps, "vy": state.vy_mps, "yaw_rate": state.yaw_rate_radps}),
        ("VEH_POSE", {"x": state.x_m, "y": state.y_m, "yaw": state.yaw_rad}),
        ("VEH_STEER_ACC", {"road_wheel_angle": state.road_wheel_angle_rad, "ax": state.ax_mps2, "ay": state.ay_mps2,
                           "drive_torque": state.drive_torque_nm}),
        ("VEH_BRAKE", {f"brake_torque_{w}": tb[i] for i, w in enumerate(WHEELS)}),
        ("VEH_WHEEL", {f"wheel_speed_{w}": ws[i] for i, w in enumerate(WHEELS)}),
    )
    frames = [packer.pack(name, values, counter=counter, saturate=True) for name, values in groups]
    return _signed(packer, STATE_AUTH, frames, counter if freshness is None else freshness)


def vehicle_state(values: dict) -> VehicleState:
    """VehicleState from {message: decoded values} of one sample."""
    t, d, p, s, b, wh = (values[name] for name in STATE_MESSAGES)
    return VehicleState(
        plant_step=int(t["plant_step"]), sim_time_s=t["plant_step"] * t["plant_dt"],
        vx_mps=d["vx"], vy_mps=d["vy"], yaw_rate_radps=d["yaw_rate"],
        yaw_rad=p["yaw"], x_m=p["x"], y_m=p["y"],
        road_wheel_angle_rad=s["road_wheel_angle"], ax_mps2=s["ax"], ay_mps2=s["ay"], drive_torque_nm=s["drive_torque"],
        brake_torque_nm=tuple(b[f"brake_torque_{w}"] for w in WHEELS),
        wheel_speed_radps=tuple(wh[f"wheel_speed_{w}"] for w in WHEELS), frame_seq=int(t["frame_seq"]),
    )


def scenario_frames(packer: Packer, info: ScenarioInfo, counter: int, freshness: int | None = None):
    per_message = {name: {} for name in SCENARIO_MESSAGES}
    for field_name, (message, signal) in _SCENARIO_SIGNALS.items():
        per_message[message][signal] = getattr(info, field_name)
    frames = [packer.pack(name, per_message[name], counter=counter) for name in SCENARIO_MESSAGES]
    return _signed(packer, SCENARIO_AUTH, frames, counter if freshness is None else freshness)


def scenario_info(values: dict) -> ScenarioInfo:
    kwargs = {}
    for field_name, (message, signal) in _SCENARIO_SIGNALS.items():
        value = values[message][signal]
        kwargs[field_name] = int(round(value)) if field_name in _INT_FIELDS else float(value)
    return ScenarioInfo(**kwargs)


def command_frames(packer: Packer, command: Command):
    """Brake frame first, steer frame last; both carry ecu_cycle mod 16 as alive counter."""
    counter = command.ecu_cycle % 16
    brake = {f"brake_torque_cmd_{w}": command.brake_torque_cmd_nm[i] for i, w in enumerate(WHEELS)}
    steer = {"road_wheel_angle_cmd": command.road_wheel_angle_cmd_rad, "ecu_cycle": command.ecu_cycle}   # rolls over (DBC)
    frames = [packer.pack("ECU_BRAKE_CMD", brake, counter=counter), packer.pack("ECU_STEER_CMD", steer, counter=counter)]
    return _signed(packer, COMMAND_AUTH, frames, command.ecu_cycle)   # freshness: the full ECU cycle k


# Each command goes out this many times back to back (brake copies, then steer copies; identical bytes):
# a copy the receiver already has is a duplicate (dbc.codec), a lost frame costs nothing. With 10 %
# independent frame loss a cycle's steer frame is then lost with 1 %, not 10 %, and the gate's timeout
# (3 cycles without a command) is not reached by chance (docs/can-contract.md §3.3). +1.6 % bus load.
COMMAND_COPIES = 2


def transmitted_command_frames(packer: Packer, command: Command):
    """What the ECU sends for a command: COMMAND_COPIES of each frame, the steer frames last, then
    the authenticator once with the SecOC profile on (a copy would only be refused as stale)."""
    brake, steer, *auth = command_frames(packer, command)
    return [brake] * COMMAND_COPIES + [steer] * COMMAND_COPIES + auth


def command(values: dict) -> Command:
    b, s = values["ECU_BRAKE_CMD"], values["ECU_STEER_CMD"]
    return Command(int(s["ecu_cycle"]), s["road_wheel_angle_cmd"], tuple(b[f"brake_torque_cmd_{w}"] for w in WHEELS))


class GroupAssembler:
    """Collects the accepted frames of a message group; emits a complete group whose
    frames all carry the same alive counter, once per counter value."""

    def __init__(self, names: tuple, build):
        self.names = names
        self.build = build
        self._last = {}
        self._emitted_counter = None

    def feed(self, name: str, values: dict, counter: int):
        if name not in self.names:
            return None
        self._last[name] = (counter, values)
        if counter == self._emitted_counter:
            return None
        if len(self._last) < len(self.names) or any(self._last[n][0] != counter for n in self.names):
            return None
        self._emitted_counter = counter
        return self.build({n: self._last[n][1] for n in self.names})

    def reset(self):
        self._last.clear()
        self._emitted_counter = None


def state_assembler() -> GroupAssembler:
    return GroupAssembler(STATE_MESSAGES, vehicle_state)


def scenario_assembler() -> GroupAssembler:
    return GroupAssembler(SCENARIO_MESSAGES, scenario_info)


def command_assembler() -> GroupAssembler:
    return GroupAssembler(COMMAND_MESSAGES, command)


def predict_state_values(name: str, values: dict, age_samples: int, sample: dict, period_s: float) -> dict:
    """A stand-in for the frame `name` of the current sample from its frame `age_samples` older.
    VEH_POSE: dead reckoning (x, y, yaw integrated over age * period with the sample's velocities
    and yaw rate, which a 10-20 ms step changes by far less than the pose); VEH_TIME: the step
    counted on; the rest: zero-order hold (their change over 20 ms is within sensor noise)."""
    dt = age_samples * period_s
    if name == "VEH_POSE":
        dyn = sample.get("VEH_DYN")
        if dyn is None:
            return values
        yaw = values["yaw"]
        c, s = math.cos(yaw), math.sin(yaw)
        return {**values, "x": values["x"] + (dyn["vx"] * c - dyn["vy"] * s) * dt,
                "y": values["y"] + (dyn["vx"] * s + dyn["vy"] * c) * dt, "yaw": yaw + dyn["yaw_rate"] * dt}
    if name == "VEH_TIME" and values["plant_dt"] > 0:
        return {**values, "plant_step": values["plant_step"] + round(dt / values["plant_dt"])}
    return values


class SampleAssembler:
    """Latest accepted frame of each message of a group, with the sample (alive counter,
    unwrapped) it belongs to. A sample is emitted when its `trigger` frame arrives or, if that
    was lost, when the first frame of a newer sample shows it is over; a message missing from it
    is stood in for by `predict(name, values, age, sample)` from its latest frame when that is at
    most `max_age` samples older and was received within `max_age_s`. Messages in `required` must
    be of the sample itself. A sample that cannot be built is counted in `voided`."""

    def __init__(self, names: tuple, build, trigger: str, required: tuple = (), max_age: int = MAX_PREDICT_SAMPLES,
                 predict=None, max_age_s: float | None = None, period_s: float | None = None):
        self.names, self.build, self.trigger = names, build, trigger
        self.required, self.max_age, self.max_age_s = set(required), max_age, max_age_s
        self.predict = predict or (lambda name, values, age, sample: values)
        self._latest = {}            # name -> (unwrapped sample number, values, rx time)
        self._open = None            # (counter, unwrapped) of the sample being received
        self._open_t = 0.0           # when its first frame came
        # a counter behind the open one is a late frame of an earlier sample only within this time;
        # after a longer gap (a burst of losses) it is a new sample whatever its counter
        self._late_s = LATE_FRAME_PERIODS * period_s if period_s else float("inf")
        self._tried = None           # unwrapped number of the last sample built (or found void)
        self.complete = self.predicted = self.voided = 0

    def feed(self, name: str, values: dict, counter: int, now: float = 0.0):
        if name not in self.names:
            return None
        out = None
        if self._open is None:
            self._open, self._open_t = (counter, 0), now
        elif (counter - self._open[0]) % 16 > 8 and now - self._open_t < self._late_s:
            # a late frame of an earlier sample (reordered): keep it, do not reopen
            self._latest[name] = (self._open[1] - (self._open[0] - counter) % 16, values, now)
            return None
        elif counter != self._open[0] or self._stale_open(now):               # a new sample (or 16 lost)
            closing = self._open[1]
            self._open = (counter, closing + ((counter - self._open[0]) % 16 or 16))
            self._open_t = now
            if self._tried != closing:
                out = self._emit(closing, now)
        self._latest[name] = (self._open[1], values, now)
        if name == self.trigger and self._tried != self._open[1]:
            out = self._emit(self._open[1], now)
        return out

    def _stale_open(self, now: float) -> bool:
        """The same counter as the open sample, but so long after its first frame that it is a new one
        (16 lost). Not while the open sample is still unbuilt (its trigger has not come) and the wait is
        within STALL_PERIODS x the late window: a sample whose frames were spread by a stalled sender
        or receiver (seen in lockstep on a loaded machine: both halves voided, the run stalled)."""
        waited = now - self._open_t
        return waited > self._late_s and (self._tried == self._open[1] or waited > STALL_PERIODS * self._late_s)

    def _emit(self, number: int, now: float):
        self._tried = number
        sample, predicted = {}, False
        for name in self.names:
            entry = self._latest.get(name)
            if entry is None:
                self.voided += 1
                return None
            n, values, rx = entry
            age = number - n
            if age == 0:
                sample[name] = values
                continue
            if name in self.required or not 0 < age <= self.max_age or (self.max_age_s is not None and now - rx > self.max_age_s):
                self.voided += 1
                return None
            sample[name] = self.predict(name, values, age, sample)
            predicted = True
        if predicted:
            self.predicted += 1
        else:
            self.complete += 1
        return self.build(sample)

    def stats(self) -> dict:
        return {"complete": self.complete, "predicted": self.predicted, "voided": self.voided}


def tolerant_state_assembler(period_s: float, wall_clock: bool = True) -> SampleAssembler:
    """Vehicle state from VEH_* frames, a lost frame predicted (predict_state_values) from one at
    most MAX_PREDICT_SAMPLES periods older, received no longer than that plus one period ago.
    wall_clock=False (lockstep): samples are told apart by their counters only, since in
    lockstep a sample's frames may arrive any time apart on a loaded machine, and a sample
    voided for that would never come again (the plant waits for its command)."""
    return SampleAssembler(STATE_MESSAGES, vehicle_state, trigger="VEH_WHEEL",
                           predict=lambda n, v, age, sample: predict_state_values(n, v, age, sample, period_s),
                           max_age_s=(MAX_PREDICT_SAMPLES + 1) * period_s if wall_clock else None,
                           period_s=period_s if wall_clock else None)


def tolerant_command_assembler(period_s: float, wall_clock: bool = True) -> SampleAssembler:
    """Commands: the steer frame (it carries the cycle number) is required; a lost brake frame is
    held from the previous cycle's (one cycle at most); the gate still checks the result.
    wall_clock=False: lockstep, as tolerant_state_assembler."""
    return SampleAssembler(COMMAND_MESSAGES, command, trigger="ECU_STEER_CMD", required=("ECU_STEER_CMD",),
                           max_age=1, max_age_s=1.5 * period_s if wall_clock else None,
                           period_s=period_s if wall_clock else None)
