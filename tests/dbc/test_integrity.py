"""Keyless integrity rules (issue #12 item 1, dbc/integrity.py): conflicts, divergence, plausibility,
and how they combine with the resynchronisation rules of issue #11 (receiver gap, gate resync)."""

import dataclasses

import pytest

from dbc import integrity, messages
from dbc.codec import Packer, Receiver
from dbc.contract import VehicleState
from dbc.limits import ECU_CYCLE_S
from plant.gate import GATE_RESYNC_REJECTIONS, GATE_TRUST_COMMANDS, SafetyGate

PERIOD = 0.010


def _state(step, x=None, y=0.0, yaw=0.0, vx=25.0, r=0.0, delta=0.0):
    t = step * 1e-3
    return VehicleState(plant_step=step, sim_time_s=t, vx_mps=vx, vy_mps=0.0, yaw_rate_radps=r, yaw_rad=yaw,
                        x_m=vx * t if x is None else x, y_m=y, road_wheel_angle_rad=delta, brake_torque_nm=(0.0,) * 4,
                        wheel_speed_radps=(80.0,) * 4, ax_mps2=0.0, ay_mps2=0.0, drive_torque_nm=0.0)


def _dyn(packer, counter, vx):
    return packer.pack("VEH_DYN", {"vx": vx, "vy": 0.0, "yaw_rate": 0.0}, counter=counter % 16)


# --- conflicts in the receiver -------------------------------------------------------------------
def test_same_counter_other_bytes_is_a_conflict_and_the_followed_frame_stays():
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 1, 25.0), now=0.0)
    assert rx.feed(_dyn(p, 1, 25.0), now=0.001) is None and rx.duplicates == 1          # an identical copy
    assert rx.feed(_dyn(p, 1, 5.0), now=0.002) is None                                   # a second sender
    assert rx.rejected["conflict"] == 1 and rx.latest("VEH_DYN")["vx"] == pytest.approx(25.0)
    assert rx.stats()["conflicts"] == {"VEH_DYN": {"payload": 1}}
    duration, cause = rx.conflict(0.05, messages.STATE_MESSAGES)
    assert duration == pytest.approx(0.048) and "VEH_DYN" in cause
    assert rx.conflict(0.05, messages.COMMAND_MESSAGES) is None                          # per message group
    assert rx.conflict(0.002 + integrity.CONFLICT_CLEAR_S + 1e-6) is None                # over after the clear time


def test_a_counter_value_coming_back_after_half_its_cycle_is_not_a_conflict_even_fast():
    rx, p = Receiver(), Packer()
    for k in range(1 + integrity.CONFLICT_WINDOW_PERIODS + 1):     # lockstep-fast: all within a millisecond
        assert rx.feed(_dyn(p, k * 2, 20.0 + k), now=k * 1e-4), k   # steps of 2: counter 0 comes back at k = 8
    assert rx.rejected_total == 0 and rx.lost_frames == integrity.CONFLICT_WINDOW_PERIODS + 1


def test_a_forged_stream_running_ahead_never_wins_while_the_followed_one_is_alive():
    rx, p = Receiver(), Packer()
    accepted = []
    for k in range(40):
        t = k * PERIOD
        got = rx.feed(_dyn(p, k, 25.0), now=t)                       # genuine
        accepted.append(got is not None)
        assert rx.feed(_dyn(p, k + 6, 5.0), now=t + 0.002) is None  # forged, 6 ahead, consistent
    assert all(accepted) and rx.latest("VEH_DYN")["vx"] == pytest.approx(25.0)
    assert rx.rejected["counter_jump"] == 1 and rx.rejected["conflict"] == 39                # 1st jump, then divergence
    assert rx.stats()["conflicts"]["VEH_DYN"] == {"divergence": 39}


def test_the_newcomer_is_followed_only_when_the_followed_stream_gives_nothing_between_its_frames():
    """Three refused jumps in a row that follow each other, with no frame of the followed stream between
    them and no conflict active: the same sender after a loss the receiver saw no gap for (it fell
    behind and read a backlog), followed from the third (issue #11's resync to a consistent sender)."""
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 0, 25.0), now=0.0)
    assert rx.feed(_dyn(p, 5, 25.0), now=0.001) is None and rx.feed(_dyn(p, 6, 25.0), now=0.002) is None
    assert rx.feed(_dyn(p, 7, 25.0), now=0.003) is not None and rx.resyncs == 1
    assert rx.rejected["counter_jump"] == 2 and rx.rejected["conflict"] == 0
    assert rx.feed(_dyn(p, 8, 25.0), now=0.013) is not None                # and on from there
    rx2 = Receiver()
    assert rx2.feed(_dyn(p, 0, 25.0), now=0.0)
    for k in range(1, 6):                                                   # interleaved with the followed stream
        assert rx2.feed(_dyn(p, k + 6, 5.0), now=0.01 * k - 0.005) is None
        assert rx2.feed(_dyn(p, k, 25.0), now=0.01 * k) is not None
    assert rx2.resyncs == 0 and rx2.rejected["conflict"] == 4 and rx2.conflict(0.05) is not None
    # with a conflict active, even a run of the newcomer with a genuine frame lost between is not followed
    for k in range(6, 10):
        assert rx2.feed(_dyn(p, k + 6, 5.0), now=0.01 * k - 0.005) is None   # the genuine frames 6..9 lost
    assert rx2.resyncs == 0 and rx2.latest("VEH_DYN")["vx"] == pytest.approx(25.0)


def test_after_a_gap_the_stream_a_periodic_sender_could_have_reached_wins_over_one_running_ahead():
    """Issue #11's resync after a loss of any length, with issue #12's rule: after a silence of the
    followed stream, a replay 4 ahead that comes first is refused, the genuine stream is taken."""
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 0, 25.0), now=0.0)
    gap = 0.06                                                           # 6 periods lost (a stall)
    assert rx.feed(_dyn(p, 6 + 4, 5.0), now=gap) is None                 # the replay: 10 > 6 + 1
    assert rx.feed(_dyn(p, 6, 25.0), now=gap + 0.001) is not None        # the genuine one
    assert rx.resyncs == 1 and rx.latest("VEH_DYN")["vx"] == pytest.approx(25.0)
    assert rx.feed(_dyn(p, 7 + 4, 5.0), now=gap + 0.005) is None and rx.feed(_dyn(p, 7, 25.0), now=gap + 0.01)


# --- plausibility ----------------------------------------------------------------------------------
def test_consistent_samples_pass_and_each_kind_of_jump_is_refused_and_counted():
    f = integrity.PlausibilityFilter()
    assert all(f.check(_state(10 * k, yaw=0.001 * k, r=0.1), k * PERIOD) for k in range(20))
    last = _state(190, yaw=0.019, r=0.1)
    assert integrity.implausibility(last, _state(200, yaw=0.020, r=0.1)) is None
    jumps = {"position": _state(200, x=25.0 * 0.2 - 30.0, yaw=0.02, r=0.1),       # x - 30 m
             "yaw": _state(200, yaw=0.1, r=0.1),
             "steer": _state(200, yaw=0.02, r=0.1, delta=0.1),                       # 0.1 rad in 10 ms
             "time": dataclasses.replace(_state(200, yaw=0.02, r=0.1), sim_time_s=0.1)}   # back in time
    for reason, bad in jumps.items():
        assert integrity.implausibility(last, bad) == reason
        assert not f.check(bad, 0.2)
    assert f.stats() == {"implausible": 4, "by_reason": {k: 1 for k in jumps}, "reanchors": 0}
    assert f.check(_state(200, yaw=0.020, r=0.1), 0.2)                                 # the genuine one still passes


def test_tolerances_hold_for_sensor_noise_and_a_lost_sample():
    prev = _state(100, x=2.5, yaw=0.01, r=0.1)
    noisy = _state(120, x=2.5 + 25.0 * 0.02 + 0.06, y=0.06, yaw=0.01 + 0.1 * 0.02 + 0.003, r=0.1, delta=0.0015)
    assert integrity.implausibility(prev, noisy) is None                               # 3 sigma of every noise, 20 ms


def test_a_silence_anchors_anew_and_a_real_move_is_followed_after_consistent_samples_without_conflict():
    f = integrity.PlausibilityFilter()
    assert f.check(_state(0), 0.0)
    assert f.check(_state(5000, x=500.0), integrity.PLAUSIBLE_ANCHOR_GAP_S + 0.01)        # after a silence
    moved = [_state(5010 + 10 * k, x=300.0 + 0.25 * k) for k in range(integrity.PLAUSIBLE_REANCHOR_SAMPLES)]
    results = [f.check(s, 0.3 + 0.01 * k) for k, s in enumerate(moved)]
    assert results == [False] * (integrity.PLAUSIBLE_REANCHOR_SAMPLES - 1) + [True] and f.reanchors == 1
    g = integrity.PlausibilityFilter()
    assert g.check(_state(0), 0.0)
    forged = [_state(10 + 10 * k, x=-30.0 + 0.25 * k) for k in range(3 * integrity.PLAUSIBLE_REANCHOR_SAMPLES)]
    assert not any(g.check(s, 0.01 * (k + 1), conflict=True) for k, s in enumerate(forged))   # a conflict: never


# --- the gate under a conflict, and with the resync rule of issue #11 -------------------------------------
def _cmd(k, angle=0.0):
    return messages.Command(k, angle, (0.0,) * 4)


def test_without_a_conflict_the_gate_resyncs_to_a_consistent_stream_and_with_one_it_does_not():
    gate = SafetyGate()
    assert gate.offer(_cmd(100), 0.0)
    refused = [gate.offer(_cmd(50 + i), ECU_CYCLE_S * (i + 1)) for i in range(GATE_RESYNC_REJECTIONS)]
    assert refused == [False] * (GATE_RESYNC_REJECTIONS - 1) + [True] and gate.resyncs == 1      # issue #11
    gate2 = SafetyGate()
    assert gate2.offer(_cmd(100), 0.0)
    assert not any(gate2.offer(_cmd(50 + i), ECU_CYCLE_S * (i + 1), conflict=True) for i in range(10))
    assert gate2.resyncs == 0 and gate2.rejected["conflict"] == 10
    assert gate2.offer(_cmd(101), 0.04, conflict=True)                                 # the trusted stream goes on


def test_a_replay_that_got_in_just_before_the_conflict_showed_is_not_trusted():
    gate = SafetyGate()
    for k in range(5):
        assert gate.offer(_cmd(k), k * ECU_CYCLE_S)
    assert gate.offer(_cmd(4 + 17), 5 * ECU_CYCLE_S)              # a forward jump, allowed (no conflict yet)
    assert not gate.offer(_cmd(4 + 18), 6 * ECU_CYCLE_S, conflict=True)      # the replay's next: not the trusted chain
    assert gate.rejected["conflict"] == 1
    early = SafetyGate()
    assert early.offer(_cmd(0), 0.0) and early.offer(_cmd(50), ECU_CYCLE_S)        # a jump ...
    for i in range(1, GATE_TRUST_COMMANDS):
        assert early.offer(_cmd(50 + i), (1 + i) * ECU_CYCLE_S)                  # ... and 9 followers
    assert not early.offer(_cmd(50 + GATE_TRUST_COMMANDS), 0.5, conflict=True)  # not trusted yet
    # a jump followed long enough with no conflict becomes the trusted chain
    for i in range(GATE_TRUST_COMMANDS + 1):
        assert gate.offer(_cmd(30 + i), (8 + i) * ECU_CYCLE_S)              # a jump to 30, then 10 followers
    assert gate.offer(_cmd(31 + GATE_TRUST_COMMANDS), 0.75, conflict=True)      # now the trusted chain


def test_a_replay_shifted_20_cycles_ahead_never_reaches_the_gate_and_steering_follows_the_ecu():
    """Issue #11: 154 genuine command frames replayed 20 cycles ahead froze the steering for 6 s.
    Now the replay's counter is 4 ahead (20 mod 16) of the stream the receiver follows: refused."""
    packer, rx, gate = Packer(), Receiver(accept=messages.COMMAND_MESSAGES), SafetyGate()
    asm = messages.tolerant_command_assembler(ECU_CYCLE_S)
    angle = [0.001 * k for k in range(200)]
    recorded = [messages.command_frames(packer, _cmd(k, angle[k])) for k in range(200)]
    applied = []
    for k in range(120):
        t = k * ECU_CYCLE_S
        frames = [(t, f) for f in messages.transmitted_command_frames(packer, _cmd(k, angle[k]))]
        if 10 <= k < 10 + 77:                                           # 77 pairs = 154 frames
            frames += [(t + 0.004, f) for f in recorded[k + 20]]
        for tf, f in frames:
            got = rx.feed(f, now=tf)
            cmd = asm.feed(*got, tf) if got else None
            if cmd is not None:
                gate.offer(cmd, tf, conflict=rx.conflict(tf, messages.COMMAND_MESSAGES) is not None)
        gate.tick(t + 0.03, 0.03)
        applied.append(gate.angle_rad)
    assert applied == pytest.approx(angle[:120], abs=1e-4)                # steering follows the genuine ECU
    assert gate.timeouts == 0
    assert sum(gate.rejected.values()) == 0 and rx.rejected["conflict"] + rx.rejected["counter_jump"] == 154
