"""`hil secoc-bench`: what the SecOC-style profile costs (dbc/secoc.py), measured on this machine.

  sign_us_per_sample        the authenticator of one sample (state: 6 frames, command: 2), on top of packing
  command_pack_us_off/on    packing an ECU cycle's command frames without / with the authenticator: the
                            added part is what the profile adds to the tick-to-command latency
  verify_us_per_frame       the receiver's filter per frame of a signed state sample (hold, verify, release)
  bus_load_pct_off/on       periodic traffic with worst-case stuffing (hil dbc-report)
Medians over --repeat timed blocks of --n operations each (time.perf_counter_ns, no other work in between).
"""

import json
import statistics
import time

from dbc import messages, secoc
from dbc.codec import Packer
from dbc.contract import VehicleState

KEY = bytes(16)


def _state(step: int) -> VehicleState:
    return VehicleState(plant_step=step, sim_time_s=step * 1e-3, vx_mps=25.0, vy_mps=0.1, yaw_rate_radps=0.01, yaw_rad=0.0,
                        x_m=10.0, y_m=0.2, road_wheel_angle_rad=0.01, ax_mps2=0.0, ay_mps2=0.5, drive_torque_nm=100.0,
                        brake_torque_nm=(0.0,) * 4, wheel_speed_radps=(80.0,) * 4)


def _median_us(fn, n: int, repeat: int, per: int = 1) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter_ns()
        for i in range(n):
            fn(i)
        times.append((time.perf_counter_ns() - t) / n / per / 1e3)
    return statistics.median(times)


def bench(n: int = 2000, repeat: int = 7) -> dict:
    from tools.dbc_report import report
    plain, signed = Packer(signer=None), Packer(signer=secoc.Signer(KEY))
    signer = signed.signer
    cmd = lambda i: messages.Command(i, 0.01, (100.0, 120.0, 30.0, 40.0))
    state_frames = messages.state_frames(plain, _state(10), 1e-3, 1)
    cmd_frames = messages.command_frames(plain, cmd(1))
    samples = [messages.state_frames(signed, _state(10 * i), 1e-3, i % 16, freshness=i) for i in range(1, n + 1)]
    flat = [f for s in samples for f in s]
    verify_times, verified, failures = [], 0, 0
    for _ in range(repeat):                  # a fresh receiver per block: every sample is new to it
        receiver = secoc.SecureInput(KEY, (messages.STATE_AUTH,))
        t = time.perf_counter_ns()
        for f in flat:
            receiver.feed(f)
        verify_times.append((time.perf_counter_ns() - t) / len(flat) / 1e3)
        verified, failures = verified + receiver.verified[messages.STATE_AUTH], failures + receiver.failures_total
    verify = statistics.median(verify_times)
    loads = report()
    result = {
        "sign_us_per_state_sample": _median_us(lambda i: signer.auth_frame(messages.STATE_AUTH, state_frames, i), n, repeat),
        "sign_us_per_command": _median_us(lambda i: signer.auth_frame(messages.COMMAND_AUTH, cmd_frames, i), n, repeat),
        "command_pack_us_off": _median_us(lambda i: messages.command_frames(plain, cmd(i)), n, repeat),
        "command_pack_us_on": _median_us(lambda i: messages.command_frames(signed, cmd(i)), n, repeat),
        "verify_us_per_frame": verify,
        "verified_samples": verified, "verify_failures": failures,
        "bus_load_pct_off": loads["bus_load_pct_profile_off"], "bus_load_pct_on": loads["bus_load_pct"],
    }
    result["added_latency_us_per_cycle"] = result["command_pack_us_on"] - result["command_pack_us_off"]
    return {k: round(v, 2) if isinstance(v, float) else v for k, v in result.items()}


def main(args) -> int:
    result = bench(args.n, args.repeat)
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"SecOC profile cost ({args.repeat} x {args.n} operations, medians):")
    for key, value in result.items():
        print(f"  {key:28s} {value}")
    return 0
