"""Synthetic traces for the analyser tests, built with the project's own Packer and
dbc.messages frame builders (nothing hand-encoded), so they follow the DBC exactly."""

import math
from dataclasses import dataclass, field

import can
import numpy as np

from dbc.codec import Packer, load_contract
from dbc.contract import ScenarioInfo, VehicleState
from dbc.messages import Command, command_frames, scenario_frames, state_frames
from dbc.reference import lane_change_reference

T_ABS0 = 1_700_000_000.0          # candump -L absolute timestamps
SPEED = 25.0
TRIGGER_X = 10.0
LAG_M = 2.0                       # the synthetic vehicle follows the reference this far behind (in x)
SKIPPED_CYCLE = 100               # the ECU "skips" this cycle: one 70 ms command gap
TICK_OFFSET_S = 0.003
CMD_DELAY_S = 0.0012


def scenario(duration_s=6.0) -> ScenarioInfo:
    return ScenarioInfo(scenario_id=3, set_id=1, speed_set_mps=SPEED, mu_nominal=0.9, wind_speed_mps=0.0, c2_mps2=5.0,
                        ref_amplitude_m=3.5, ref_slope_per_m=0.154, ref_inflection_x_m=TRIGGER_X + 26.0,
                        trigger_x_m=TRIGGER_X, lead_rear_x_m=TRIGGER_X + 1.95 + 30.0, lead_center_y_m=0.0,
                        lead_length_m=4.6, lead_width_m=1.8, prebrake_decel_mps2=0.0, prebrake_start_x_m=0.0,
                        duration_s=duration_s)


def vehicle(t, info: ScenarioInfo, lateral_gain=1.0):
    """Pose and rates of a vehicle driving the reference path LAG_M behind, at constant speed."""
    x = SPEED * t
    y, psi, r = lane_change_reference(x - LAG_M, SPEED, info.ref_amplitude_m * lateral_gain, info.ref_slope_per_m,
                                      info.ref_inflection_x_m)
    return x, y, psi, r


def cmd_times(duration_s):
    """(cycle, bus time) of the commands: 35 ms ticks, +0.4 ms late every 7th, one skipped."""
    out = []
    k = 0
    while TICK_OFFSET_S + k * 0.035 + CMD_DELAY_S < duration_s:
        if k != SKIPPED_CYCLE:
            out.append((k, TICK_OFFSET_S + k * 0.035 + CMD_DELAY_S + (0.0004 if k % 7 == 0 else 0.0)))
        k += 1
    return out


@dataclass
class Synth:
    messages: list                       # can.Message with relative timestamps, sorted
    info: ScenarioInfo
    t_state: np.ndarray                  # sim time = bus time of the state samples
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    state_done_t: np.ndarray             # bus time the last frame of each state burst went out
    cmd: list                            # (cycle, bus time)
    extra: dict = field(default_factory=dict)


def build(duration_s=6.0, with_scenario=True, start_s=0.0, lateral_gain=1.0) -> Synth:
    contract = load_contract()
    packer = Packer(contract)
    info = scenario(duration_s)
    items = []
    ts = np.arange(0.0, duration_s, 0.010)
    ts = ts[ts >= start_s - 1e-9]
    x, y, psi, r = vehicle(ts, info, lateral_gain)
    done = []
    for i, t in enumerate(ts):
        step = int(round(t / 0.001))
        st = VehicleState(plant_step=step, sim_time_s=t, vx_mps=SPEED, vy_mps=0.2 * r[i], yaw_rate_radps=r[i],
                          yaw_rad=psi[i], x_m=x[i], y_m=y[i], road_wheel_angle_rad=0.5 * r[i] / SPEED * 2.7,
                          brake_torque_nm=(300.0 * max(0.0, math.sin(t)), 0.0, 100.0, 50.0),
                          wheel_speed_radps=(80.0, 80.0, 80.0, 80.0), ax_mps2=0.0, ay_mps2=SPEED * r[i],
                          drive_torque_nm=200.0)
        frames = state_frames(packer, st, 0.001, counter=step // 10 % 16)
        for j, f in enumerate(frames):
            items.append((t + 0.0002 * j, f))
        done.append(t + 0.0002 * (len(frames) - 1))
    if with_scenario:
        for m, t in enumerate(np.arange(0.005, duration_s, 0.1)):
            for j, f in enumerate(scenario_frames(packer, info, counter=m % 16)):
                items.append((t + 0.0001 * j, f))
    cmds = [(k, t) for k, t in cmd_times(duration_s) if t >= start_s]
    for k, t in cmds:
        tick = TICK_OFFSET_S + k * 0.035
        rwa = float(vehicle(np.array([tick]), info, lateral_gain)[3][0]) * 2.7 / SPEED
        cf = command_frames(packer, Command(k, rwa, (400.0, 0.0, 120.0, 0.0)))
        mode = 0 if k < 3 else (2 if k in (50, 51) else 1)
        status = packer.pack("ECU_STATUS", {"ecu_mode": mode, "solver_status": 0, "sqp_iterations": 1,
                                            "qp_iterations": 8, "solve_time": 0.001 + 0.00001 * (k % 10),
                                            "ecu_cycle": k % 65536, "consecutive_misses": 1 if k in (50, 51, 52) else 0})
        misses = 2 + sum(1 for c in (50, 51, 52) if k >= c)
        counters = packer.pack("ECU_COUNTERS", {"deadline_miss_count": misses, "overrun_count": 1 if k > SKIPPED_CYCLE else 0,
                                                "fallback_cycle_count": sum(1 for c in (50, 51) if k >= c),
                                                "stale_input_count": 0, "rejected_frame_count": 0})
        timing = packer.pack("ECU_TIMING", {"solver_failure_count": 0, "max_lateness": 0.0004, "cycle_latency": 0.0012,
                                            "input_age": 0.004 + 0.0001 * (k % 5), "wakeup_lateness": 0.00005})
        yr, pr, rr = lane_change_reference(SPEED * tick, SPEED, 3.5, 0.154, info.ref_inflection_x_m)
        ref = packer.pack("ECU_REF", {"y_ref": float(yr), "psi_ref": float(pr), "r_ref": float(rr)})
        for j, f in enumerate(cf + [status, counters, timing, ref]):
            items.append((t + 0.0001 * j, f))
    items.sort(key=lambda it: it[0])
    messages = []
    for t, f in items:
        f.timestamp = t
        f.channel = "vcan0"
        messages.append(f)
    return Synth(messages, info, ts, x, y, psi, np.asarray(done), cmds)


def unknown_frame(t):
    return can.Message(timestamp=t, arbitration_id=0x7FF, data=bytes(8), is_extended_id=False, channel="vcan0")


def corrupt_crc(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[0] ^= 0x01                    # payload changes, CRC byte stays: the E2E check must fail
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, data=data, is_extended_id=False,
                       channel=msg.channel)


def write_log(path, messages, absolute=True, candump_style=False):
    """candump -L log: via python-can's Logger (hil record), or lines as candump -L prints them."""
    off = T_ABS0 if absolute else 0.0
    if candump_style:
        with open(path, "w") as f:
            for m in messages:
                f.write(f"({m.timestamp + off:.6f}) vcan0 {m.arbitration_id:03X}#{bytes(m.data).hex().upper()}\n")
        return path
    with can.Logger(str(path)) as logger:
        for m in messages:
            copy = can.Message(timestamp=m.timestamp + off, arbitration_id=m.arbitration_id, data=m.data,
                               is_extended_id=m.is_extended_id, channel="vcan0")
            logger.on_message_received(copy)
    return path

