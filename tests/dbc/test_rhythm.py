"""The rhythm rule (dbc.integrity.Rhythm, docs/can-contract.md §3.2): a frame before its slot is an
intruder's; a sender that caught up is followed again after RHYTHM_REANCHOR_FRAMES early frames."""

import pytest

from dbc import integrity, messages
from dbc.codec import Packer, Receiver
from dbc.limits import ECU_CYCLE_S

PERIOD = 0.010
TOL = integrity.RHYTHM_EARLY_PERIODS * PERIOD          # 2.5 ms for the 10 ms VEH_* frames


def _dyn(packer, counter, vx):
    return packer.pack("VEH_DYN", {"vx": vx, "vy": 0.0, "yaw_rate": 0.0}, counter=counter % 16)


def test_on_time_and_late_frames_pass_and_one_before_its_slot_by_more_than_the_tolerance_does_not():
    r = integrity.Rhythm()
    for k in range(integrity.RHYTHM_MIN_FRAMES - 1):
        assert not r.early(-3 + k, (-3 + k) * PERIOD, PERIOD)
    assert not r.early(0, 0.0, PERIOD)                  # the phase: 0
    assert not r.early(1, 0.010 + 0.004, PERIOD)        # 4 ms late
    assert not r.early(2, 0.020, PERIOD)
    assert r.early(3, 0.030 - TOL - 1e-4, PERIOD)       # just beyond the tolerance before its slot
    assert not r.early(3, 0.030 - TOL + 1e-4, PERIOD)   # just within it: taken, and the slot moves earlier by ...
    step = integrity.RHYTHM_SLOT_DESCENT_PERIODS * PERIOD
    assert r.early(4, 0.040 - TOL - step - 1e-4, PERIOD)   # ... one descent step at most: no walking it towards a forger


def test_frames_slipping_in_within_the_tolerance_need_dozens_of_frames_to_walk_the_slot_a_pre_emption_away():
    r = integrity.Rhythm()
    for k in range(8):
        assert not r.early(k, k * PERIOD, PERIOD)      # the phase: 0
    assert r.early(8, 8 * PERIOD - PERIOD + 1e-4, PERIOD)   # a counter pre-emption (a period early) is refused
    k, target = 8, -(1.0 - integrity.RHYTHM_EARLY_PERIODS) * PERIOD
    while min(r.phases) > target and k < 1000:         # each frame as early as the tolerance lets it be taken
        assert not r.early(k, k * PERIOD + min(r.phases) - TOL + 1e-6, PERIOD)
        k += 1
    walked = k - 8
    assert walked >= 0.75 / integrity.RHYTHM_SLOT_DESCENT_PERIODS - 1   # 75 frames, each a genuine counter taken (a conflict)


def test_an_anchor_above_the_jitter_floor_moves_down_and_no_genuine_frame_is_refused():
    # the hour's soak at 2580 s: after a resync the phase was anchored on 4 frames, ~1 ms above where the
    # stream's frames really arrived, and a frame 2.57 ms before that anchor (at the jitter's floor) was refused
    import numpy as np
    rng = np.random.default_rng(7)
    r = integrity.Rhythm()
    for k in range(integrity.RHYTHM_MIN_FRAMES):
        assert not r.early(k, k * PERIOD + 0.0, PERIOD)
    jitter = rng.uniform(-0.0026, 0.0004, 6000)        # arrivals 2.6 ms before to 0.4 ms after the anchor
    refused = [k for k, j in enumerate(jitter, start=integrity.RHYTHM_MIN_FRAMES)
               if r.early(k, k * PERIOD + j, PERIOD)]
    assert refused == [] and r.reanchors == 0
    assert r.early(10_000, 10_000 * PERIOD - 0.0026 - TOL - 1e-4, PERIOD)   # and it still judges: the floor, less the tolerance


def test_a_sender_pre_empting_every_counter_is_refused_and_the_genuine_stream_followed():
    rx, p = Receiver(rhythm=("VEH_DYN",)), Packer()
    taken = []
    for k in range(50):
        t = k * PERIOD + (0.003 if k % 7 == 3 else 0.0)    # the genuine sender, now and then 3 ms late
        got = rx.feed(_dyn(p, k, 25.0), now=t)
        taken.append(got is not None)
        if k >= 5:                                         # the forger: counter + 1, 1 ms after the genuine frame
            assert rx.feed(_dyn(p, k + 1, 5.0), now=t + 0.001) is None
    assert all(taken) and rx.latest("VEH_DYN")["vx"] == pytest.approx(25.0)
    assert rx.rejected["early"] == 45 and rx.rejected["conflict"] == 0
    assert rx.stats()["intruders"] == {"VEH_DYN": {"early": 45}}
    assert rx.conflict(49 * PERIOD, messages.STATE_MESSAGES) is None    # an intruder refused is not a conflict to hold on
    assert rx.intruders.active(49 * PERIOD) is not None


def test_without_the_rule_the_same_forger_takes_the_counters_and_the_genuine_frames_conflict():
    rx, p = Receiver(), Packer()                           # lockstep / the rule off: as before
    for k in range(20):
        rx.feed(_dyn(p, k, 25.0), now=k * PERIOD)
        rx.feed(_dyn(p, k + 1, 5.0), now=k * PERIOD + 0.001)
    assert rx.rejected["conflict"] == 19 and rx.rejected["early"] == 0
    assert rx.latest("VEH_DYN")["vx"] == pytest.approx(5.0)


def test_a_sender_that_was_late_and_catches_up_is_followed_after_the_reanchor_frames():
    rx, p = Receiver(rhythm=("VEH_DYN",)), Packer()
    for k in range(20):                                    # 6 ms late for a while, then on time (shift 6 ms earlier)
        rx.feed(_dyn(p, k, 25.0), now=k * PERIOD + 0.006)
    got = [rx.feed(_dyn(p, k, 26.0), now=k * PERIOD) is not None for k in range(20, 30)]
    n = integrity.RHYTHM_REANCHOR_FRAMES
    assert got == [False] * (n - 1) + [True] * (10 - n + 1)
    assert rx.rejected["early"] == n - 1 and rx.stats()["rhythm_reanchors"] == 1 and rx.lost_frames == n - 1


def test_a_first_frame_late_does_not_cost_the_next_ones():
    r = integrity.Rhythm()
    assert not r.early(0, 0.020, PERIOD)                # 20 ms late (the first cycle of a starting sender)
    assert not any(r.early(k, k * PERIOD, PERIOD) for k in range(1, 20))


def test_a_gap_resync_anchors_the_rhythm_anew():
    rx, p = Receiver(rhythm=("VEH_DYN",)), Packer()
    for k in range(10):
        assert rx.feed(_dyn(p, k, 25.0), now=k * PERIOD)
    # silent for 0.5 s, then a sender at another phase (a restart): taken, and its next frames too
    t = 0.6 + 0.004
    assert rx.feed(_dyn(p, 3, 25.0), now=t) and rx.resyncs == 1
    assert all(rx.feed(_dyn(p, 3 + j, 25.0), now=t + j * PERIOD) for j in range(1, 10))
    assert rx.rejected_total == 0


def test_commands_early_by_most_of_a_cycle_are_refused_even_after_a_late_ecu_cycle():
    rx, p = Receiver(accept=messages.COMMAND_MESSAGES, rhythm=messages.COMMAND_MESSAGES), Packer()
    refused = 0
    for k in range(30):
        t = k * ECU_CYCLE_S + (0.009 if k % 5 == 4 else 0.0)    # a solve at the 10 ms deadline now and then
        for f in messages.transmitted_command_frames(p, messages.Command(k, 0.0, (0.0,) * 4)):
            rx.feed(f, now=t)
        if k >= 3:
            for f in messages.command_frames(p, messages.Command(k + 1, -0.1, (400.0, 0.0, 0.0, 0.0))):
                refused += rx.feed(f, now=t + 0.001) is None
    assert refused == 2 * 27 and rx.rejected["early"] == 2 * 27 and rx.rejected["conflict"] == 0
    assert rx.stats()["accepted"]["ECU_STEER_CMD"] == 30 and rx.duplicates == 60


# --- the ECU's judge of a state conflict (dbc.integrity.ConflictJudge) --------------------------
def test_a_conflict_is_told_apart_while_the_other_senders_samples_are_refused_as_implausible():
    j = integrity.ConflictJudge()
    assert j.unresolved(None, 1.0) is None
    assert j.unresolved((0.1, "c"), 1.0) == (0.1, "c")                 # no refusal seen: not told apart
    j.refused(1.0)
    assert j.unresolved((0.3, "c"), 1.0 + integrity.CONFLICT_CLEAR_S) is None       # told apart: solve on
    d, _ = j.unresolved((0.5, "c"), 1.0 + integrity.CONFLICT_CLEAR_S + 0.05)         # refusals stopped 0.2 s ago ...
    assert d == pytest.approx(0.05)                                    # ... counted from then, not the episode start
    assert j.told_apart_checks == 1 and j.unresolved_longest_s == pytest.approx(0.1)


def test_a_rival_to_a_used_sample_voids_told_apart_until_the_rivals_stop():
    """A plausible forger a little before the genuine slot wins every counter: the samples used are its
    own, and the genuine frames come second, refused as payload conflicts on the counters those samples
    were built from. A mixed sample refused now and then is then no evidence: not told apart."""
    j = integrity.ConflictJudge()
    j.used({"VEH_TIME": 5, "VEH_POSE": 5})
    j.rival("VEH_POSE", 9, 1.0)                                        # a counter no used sample had: no rival
    assert j.rivals == 0
    j.refused(1.0)
    assert j.unresolved((0.1, "c"), 1.05) is None                      # told apart
    j.rival("VEH_POSE", 5, 1.1)                                        # the frame a used sample was built from, rivalled
    assert j.rivals == 1
    d, _ = j.unresolved((0.3, "c"), 1.15)
    assert d == pytest.approx(0.05)                                    # not told apart, counted from the first rival
    j.refused(1.2)
    assert j.unresolved((0.4, "c"), 1.25) is not None                  # a refusal does not undo a recent rival ...
    assert j.unresolved((0.6, "c"), 1.1 + integrity.CONFLICT_CLEAR_S + 0.01) is None    # ... rivals over: told apart


def test_the_plausibility_filter_does_not_anchor_anew_on_a_forger_after_a_gap_under_a_conflict():
    from dbc.contract import VehicleState

    def st(step, x):
        return VehicleState(plant_step=step, sim_time_s=step * 1e-3, vx_mps=25.0, vy_mps=0.0, yaw_rate_radps=0.0,
                            yaw_rad=0.0, x_m=x, y_m=0.0, road_wheel_angle_rad=0.0, brake_torque_nm=(0.0,) * 4,
                            wheel_speed_radps=(80.0,) * 4, ax_mps2=0.0, ay_mps2=0.0, drive_torque_nm=0.0)
    f = integrity.PlausibilityFilter()
    assert f.check(st(0, 0.0), 0.0)
    late = integrity.PLAUSIBLE_ANCHOR_GAP_S + 0.05
    assert not f.check(st(250, 6.25 - 30.0), late, conflict=True)       # the forger's, after a gap: refused
    assert f.check(st(250, 6.25 - 30.0), late + 0.01, conflict=False)   # no conflict: a silence anchors anew


def test_a_backlog_delivered_in_a_burst_at_the_start_does_not_cost_the_frames_after_it():
    r = integrity.Rhythm()
    # a receiver that started 200 ms late: 20 frames at once, then the stream on time
    assert not any(r.early(k, 0.200 + k * 1e-5, PERIOD) for k in range(20))
    assert not any(r.early(k, k * PERIOD, PERIOD) for k in range(21, 40))
    assert r.early(40, 40 * PERIOD - 0.005, PERIOD)           # and then judged


def test_a_receiver_that_stalled_keeps_the_streams_phase_and_refuses_none_of_its_frames():
    # the ECU stalled 72 ms (the machine, as in the hour's soak): the frames queued meanwhile come in a
    # burst, then the stream goes on at its old phase. A gap resync whose counter the sender could have
    # reached keeps the position and the phase; anchoring anew on the burst and the next few (1 ms late)
    # frames refused the later ones at the jitter's floor
    rx, p = Receiver(rhythm=("VEH_DYN",)), Packer()
    for k in range(20):
        assert rx.feed(_dyn(p, k, 25.0), now=k * PERIOD)
    burst = [rx.feed(_dyn(p, k, 25.0), now=0.262 + (k - 20) * 1e-5) for k in range(20, 26)]
    late = [rx.feed(_dyn(p, k, 25.0), now=k * PERIOD + 0.001) for k in range(26, 30)]
    floor = [rx.feed(_dyn(p, k, 25.0), now=k * PERIOD - 0.002) for k in range(30, 40)]
    assert all(burst) and all(late) and all(floor)
    assert rx.resyncs == 1 and rx.rejected_total == 0 and rx.lost_frames == 0
    assert rx.feed(_dyn(p, 40, 5.0), now=40 * PERIOD - 0.002 - TOL - 0.001) is None   # and it still judges
    assert rx.rejected["early"] == 1


def test_a_gap_resync_counts_the_frames_lost_in_the_gap():
    rx, p = Receiver(rhythm=("VEH_DYN",)), Packer()
    for k in range(10):
        rx.feed(_dyn(p, k, 25.0), now=k * PERIOD)
    assert rx.feed(_dyn(p, 15, 25.0), now=15 * PERIOD)     # frames 10-14 never came (50 ms + a period of silence)
    assert rx.resyncs == 1 and rx.lost_frames == 5
    assert all(rx.feed(_dyn(p, k, 25.0), now=k * PERIOD) for k in range(16, 30)) and rx.rejected_total == 0


def test_only_conflicts_close_together_make_a_sustained_stretch():
    """`hil analyze`'s command_payload_conflict_s: a forger winning every 35 ms counter is one stretch;
    random CRC passes a few times a second (a flood) are not, though no 0.2 s goes by without one."""
    period = 0.035
    every_cycle = [1.0 + k * period for k in range(12)]
    assert integrity.sustained_s(every_cycle, integrity.SUSTAINED_GAP_PERIODS * period) == pytest.approx(11 * period)
    sporadic = [1.0, 1.15, 1.33, 1.5]                                   # 0.15-0.18 s apart: one 0.5 s episode before
    assert integrity.sustained_s(sporadic, integrity.SUSTAINED_GAP_PERIODS * period) == 0.0
    assert integrity.sustained_s([], 0.07) == 0.0
