"""Loss-tolerant receive: counter resynchronisation after a gap, samples built from the
freshest frames with a predicted stand-in for a lost one (dbc.codec, dbc.messages)."""

import pytest

from dbc import messages
from dbc.codec import COUNTER_WINDOW_PERIODS, Packer, Receiver
from dbc.contract import VehicleState

PERIOD = 0.010


def _state(step, x=0.0, yaw=0.0):
    return VehicleState(plant_step=step, sim_time_s=step * 1e-3, vx_mps=20.0, vy_mps=0.5, yaw_rate_radps=0.2,
                        yaw_rad=yaw, x_m=x, y_m=1.0, road_wheel_angle_rad=0.01, ax_mps2=0.1, ay_mps2=0.2,
                        drive_torque_nm=0.0, brake_torque_nm=(10.0, 20.0, 30.0, 40.0), wheel_speed_radps=(60.0,) * 4)


def _samples(n):
    packer = Packer()
    return [messages.state_frames(packer, _state(10 * k, x=0.2 * k, yaw=0.002 * k), 1e-3, k % 16) for k in range(n)]


def test_counter_resynchronises_on_the_first_good_frame_after_a_gap_longer_than_the_window():
    rx = Receiver()
    frames = [s[1] for s in _samples(20)]                  # VEH_DYN of 20 samples
    assert rx.feed(frames[0], now=0.0)
    assert rx.feed(frames[5], now=0.05) is not None          # 4 lost (delta 5), 50 ms > 3.5 periods: resync
    assert rx.resyncs == 1 and rx.rejected["counter_jump"] == 0
    assert rx.feed(frames[6], now=0.06)
    assert rx.feed(frames[11], now=0.06 + 0.9 * COUNTER_WINDOW_PERIODS * PERIOD) is None   # a jump without the gap
    assert rx.rejected["counter_jump"] == 1
    assert rx.feed(frames[6], now=0.2) is not None           # after a long gap even the counter seen last is taken
    assert rx.resyncs == 2


def test_a_lost_frame_is_predicted_instead_of_voiding_the_sample():
    asm = messages.tolerant_state_assembler(PERIOD)
    samples = _samples(6)
    out = []
    for k, frames in enumerate(samples):
        for i, frame in enumerate(frames):
            if k == 2 and i == 2:
                continue                                      # VEH_POSE of sample 2 lost
            if k == 4 and i == 5:
                continue                                      # VEH_WHEEL (the trigger) of sample 4 lost
            accepted = Receiver().feed(frame, now=0.0)
            state = asm.feed(*accepted, now=k * PERIOD + i * 1e-4)
            if state is not None:
                out.append(state)
    assert [s.plant_step for s in out] == [0, 10, 20, 30, 40, 50]    # sample 4 emitted when sample 5 began
    assert asm.stats() == {"complete": 4, "predicted": 2, "voided": 0}
    s2, truth = out[2], _state(20, x=0.4, yaw=0.004)
    # dead reckoning of the pose from sample 1 over one 10 ms period with sample 2's velocities
    assert s2.x_m == pytest.approx(0.2 + 20.0 * PERIOD, abs=2e-3) and s2.yaw_rad == pytest.approx(0.002 + 0.2 * PERIOD, abs=1e-4)
    assert s2.y_m == pytest.approx(1.0 + 0.5 * PERIOD + 20.0 * 0.002 * PERIOD, abs=2e-3)
    assert s2.vx_mps == pytest.approx(truth.vx_mps, abs=0.01)
    assert out[4].wheel_speed_radps == pytest.approx((60.0,) * 4, abs=0.01)       # held from sample 3


def test_a_frame_older_than_two_samples_voids_the_sample_and_commands_need_their_steer_frame():
    asm = messages.tolerant_state_assembler(PERIOD)
    samples = _samples(5)
    out = []
    for k, frames in enumerate(samples):
        for i, frame in enumerate(frames):
            if 1 <= k <= 3 and i == 3:
                continue                                      # VEH_STEER_ACC lost three samples in a row
            state = asm.feed(*Receiver().feed(frame, now=0.0), now=k * PERIOD)
            if state is not None:
                out.append(state.plant_step)
    assert out == [0, 10, 20, 40] and asm.voided == 1
    cmds = messages.tolerant_command_assembler(0.035)
    packer = Packer()
    got = []
    for k in range(4):
        brake, steer = messages.command_frames(packer, messages.Command(k, 0.01 * k, (100.0 * k,) * 4))
        for frame in ((steer,) if k == 1 else (brake,) if k == 2 else (brake, steer)):
            c = cmds.feed(*Receiver().feed(frame, now=0.0), now=k * 0.035)
            if c is not None:
                got.append(c)
    assert [c.ecu_cycle for c in got] == [0, 1, 3]                   # cycle 2 lost its steer frame: no command
    assert got[1].brake_torque_cmd_nm == (0.0,) * 4                  # cycle 1's brake held from cycle 0
    assert got[2].brake_torque_cmd_nm == pytest.approx((300.0,) * 4, abs=0.5)


def test_after_a_burst_of_losses_the_first_complete_sample_is_taken_whatever_its_counter():
    for lost in (3, 9, 11, 15, 16, 17):
        asm = messages.tolerant_state_assembler(PERIOD)
        samples = _samples(lost + 3)
        steps = []
        for k, frames in enumerate(samples):
            if 1 <= k <= lost:
                continue                                   # a burst: `lost` whole samples gone
            for frame in frames:
                state = asm.feed(*Receiver().feed(frame, now=0.0), now=k * PERIOD)
                if state is not None:
                    steps.append(state.plant_step)
        assert steps == [0, 10 * (lost + 1), 10 * (lost + 2)], lost


def test_a_late_frame_of_the_previous_sample_does_not_open_a_new_one():
    asm = messages.tolerant_state_assembler(PERIOD)
    s = _samples(3)
    got = []
    order = list(s[0]) + [s[1][0], s[1][1]] + [s[0][2]] + list(s[1][2:]) + list(s[2])   # sample 0's pose again, late
    for i, frame in enumerate(order):
        state = asm.feed(*Receiver().feed(frame, now=0.0), now=i * 1e-3)
        if state is not None:
            got.append(state.plant_step)
    assert got == [0, 10, 20]


def test_a_sample_whose_frames_a_stall_spread_out_is_built_once_not_voided():
    """Seen in lockstep on a loaded machine: the six frames of one sample arrived over more than the
    late window; both halves were voided and the lockstep run stalled for want of that sample."""
    asm, rx = messages.tolerant_state_assembler(PERIOD), Receiver()
    first, second = _samples(2)
    times = [0.0, 0.0001, 0.06, 0.0601, 0.0602, 0.0603]              # a 60 ms stall after the second frame
    built = [asm.feed(*rx.feed(f, now=t), t) for f, t in zip(first, times)]
    assert [s is not None for s in built] == [False] * 5 + [True] and asm.voided == 0 and asm.complete == 1
    built = [asm.feed(*rx.feed(f, now=0.2 + t), 0.2 + t) for f, t in zip(second, times)]
    assert sum(s is not None for s in built) == 1 and asm.voided == 0 and asm.complete == 2


def test_in_lockstep_a_sample_whose_frames_arrive_far_apart_is_still_one_sample():
    """On a loaded machine the six frames of a lockstep sample have arrived 50 ms apart; the
    wall-clock window took that for 16 lost samples and voided it, and the run stalled (the
    plant waits for a command for that very sample). Lockstep tells samples apart by counter; in
    real time the stall rule (STALL_PERIODS) keeps such a sample open until its trigger comes."""
    for wall_clock, expected in ((True, [0, 10, 20]), (False, [0, 10, 20])):
        asm = messages.tolerant_state_assembler(PERIOD, wall_clock=wall_clock)
        out = []
        for k, frames in enumerate(_samples(3)):
            for i, frame in enumerate(frames):
                now = k * 1.0 + (0.05 if i else 0.0)          # the first frame, then the rest 50 ms later
                state = asm.feed(*Receiver().feed(frame, now=0.0), now=now)
                if state is not None:
                    out.append(state.plant_step)
        assert out == expected, wall_clock
    assert asm.stats()["voided"] == 0
