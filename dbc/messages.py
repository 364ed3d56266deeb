"""Typed frames: dbc.contract dataclasses <-> the DBC's messages.

Frames of one sample (the six VEH_* frames of a plant step, the four SCN_* frames of
a scenario announcement, the two command frames of an ECU cycle) share one alive
counter value; the assemblers below only emit a value when every frame of a group
carries the same counter, so a consumer never mixes two samples.
"""

from dataclasses import dataclass

from dbc.codec import Packer
from dbc.contract import ScenarioInfo, VehicleState
from dbc.limits import WHEELS

STATE_MESSAGES = ("VEH_TIME", "VEH_DYN", "VEH_POSE", "VEH_STEER_ACC", "VEH_BRAKE", "VEH_WHEEL")
SCENARIO_MESSAGES = ("SCN_INFO", "SCN_REF", "SCN_LEAD", "SCN_BRAKE")
COMMAND_MESSAGES = ("ECU_BRAKE_CMD", "ECU_STEER_CMD")   # the steer frame completes a cycle's command
ECU_TELEMETRY_MESSAGES = ("ECU_STATUS", "ECU_COUNTERS", "ECU_TIMING", "ECU_REF")
ECU_MODES = ("INIT", "ACTIVE", "FALLBACK", "FAULT")
SOLVER_STATUS = ("OK", "MAX_ITER", "QP_FAIL", "NON_FINITE", "INFEASIBLE", "NOT_RUN", "TIMEOUT", "INJECTED_FAIL")

_SCENARIO_SIGNALS = {   # ScenarioInfo field -> (message, signal)
    "scenario_id": ("SCN_INFO", "scenario_id"), "set_id": ("SCN_INFO", "set_id"),
    "speed_set_mps": ("SCN_INFO", "speed_set"), "mu_nominal": ("SCN_INFO", "mu_nominal"),
    "wind_speed_mps": ("SCN_INFO", "wind_speed"), "c2_mps2": ("SCN_INFO", "c2"),
    "ref_amplitude_m": ("SCN_REF", "ref_amplitude"), "ref_slope_per_m": ("SCN_REF", "ref_slope"),
    "ref_inflection_x_m": ("SCN_REF", "ref_inflection_x"), "trigger_x_m": ("SCN_REF", "trigger_x"),
    "lead_rear_x_m": ("SCN_LEAD", "lead_rear_x"), "lead_center_y_m": ("SCN_LEAD", "lead_center_y"),
    "lead_length_m": ("SCN_LEAD", "lead_length"), "lead_width_m": ("SCN_LEAD", "lead_width"),
    "duration_s": ("SCN_LEAD", "duration"),
    "prebrake_decel_mps2": ("SCN_BRAKE", "prebrake_decel"), "prebrake_start_x_m": ("SCN_BRAKE", "prebrake_start_x"),
}
_INT_FIELDS = ("scenario_id", "set_id")


@dataclass(frozen=True)
class Command:
    """One ECU cycle's actuator command, as the plant receives it."""
    ecu_cycle: int
    road_wheel_angle_cmd_rad: float
    brake_torque_cmd_nm: tuple


def state_frames(packer: Packer, state: VehicleState, plant_dt_s: float, counter: int):
    """The six frames of one plant sample (values saturate at the signal ranges, like a sensor)."""
    tb, ws = state.brake_torque_nm, state.wheel_speed_radps
    groups = (
        ("VEH_TIME", {"plant_step": state.plant_step % 2 ** 32, "plant_dt": plant_dt_s}),
        ("VEH_DYN", {"vx": state.vx_mps, "vy": state.vy_mps, "yaw_rate": state.yaw_rate_radps}),
        ("VEH_POSE", {"x": state.x_m, "y": state.y_m, "yaw": state.yaw_rad}),
        ("VEH_STEER_ACC", {"road_wheel_angle": state.road_wheel_angle_rad, "ax": state.ax_mps2, "ay": state.ay_mps2,
                           "drive_torque": state.drive_torque_nm}),
        ("VEH_BRAKE", {f"brake_torque_{w}": tb[i] for i, w in enumerate(WHEELS)}),
        ("VEH_WHEEL", {f"wheel_speed_{w}": ws[i] for i, w in enumerate(WHEELS)}),
    )
    return [packer.pack(name, values, counter=counter, saturate=True) for name, values in groups]


def vehicle_state(values: dict) -> VehicleState:
    """VehicleState from {message: decoded values} of one sample."""
    t, d, p, s, b, wh = (values[name] for name in STATE_MESSAGES)
    return VehicleState(
        plant_step=int(t["plant_step"]), sim_time_s=t["plant_step"] * t["plant_dt"],
        vx_mps=d["vx"], vy_mps=d["vy"], yaw_rate_radps=d["yaw_rate"],
        yaw_rad=p["yaw"], x_m=p["x"], y_m=p["y"],
        road_wheel_angle_rad=s["road_wheel_angle"], ax_mps2=s["ax"], ay_mps2=s["ay"], drive_torque_nm=s["drive_torque"],
        brake_torque_nm=tuple(b[f"brake_torque_{w}"] for w in WHEELS),
        wheel_speed_radps=tuple(wh[f"wheel_speed_{w}"] for w in WHEELS),
    )


def scenario_frames(packer: Packer, info: ScenarioInfo, counter: int):
    per_message = {name: {} for name in SCENARIO_MESSAGES}
    for field_name, (message, signal) in _SCENARIO_SIGNALS.items():
        per_message[message][signal] = getattr(info, field_name)
    return [packer.pack(name, per_message[name], counter=counter) for name in SCENARIO_MESSAGES]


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
    steer = {"road_wheel_angle_cmd": command.road_wheel_angle_cmd_rad, "ecu_cycle": command.ecu_cycle % 65536}
    return [packer.pack("ECU_BRAKE_CMD", brake, counter=counter), packer.pack("ECU_STEER_CMD", steer, counter=counter)]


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
