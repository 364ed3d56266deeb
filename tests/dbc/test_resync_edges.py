"""Exact counts and bounds of the conflict and resync rules (dbc.codec.Receiver with dbc/integrity.py,
plant.gate's trusted chain), written against the mutants `tools/mutation.sh` found alive after those
rules were merged: each test pins a bound or a count a user reads in the receiver's or gate's stats."""

import pytest

from dbc import integrity, messages
from dbc.codec import COUNTER_WINDOW_PERIODS, DUPLICATE_WITHIN_PERIODS, RESYNC_JUMP_FRAMES, Packer, Receiver
from dbc.limits import ECU_CYCLE_S, GATE_COMMAND_TIMEOUT_CYCLES, RX_COUNTER_FAIL_LIMIT
from plant.gate import CYCLE_MODULO, GATE_TRUST_COMMANDS, SafetyGate

PERIOD = 0.010                     # VEH_DYN, VEH_TIME (GenMsgCycleTime 10)
SCN_PERIOD = 0.100                 # SCN_INFO (GenMsgCycleTime 100)


def _dyn(packer, counter, vx=25.0):
    return packer.pack("VEH_DYN", {"vx": vx, "vy": 0.0, "yaw_rate": 0.0}, counter=counter % 16)


def _time(packer, counter, step=0):
    return packer.pack("VEH_TIME", {"plant_step": step, "plant_dt": 0.001, "frame_seq": 0}, counter=counter % 16)


def _scn(packer, counter, scenario=1):
    return packer.pack("SCN_INFO", {"scenario_id": scenario, "set_id": 0, "speed_set": 20.0, "mu_nominal": 1.0,
                                    "wind_speed": 0.0, "c2": 0.0}, counter=counter % 16)


def _after_gap(counter, gap_s, vx=25.0):
    """A receiver that followed VEH_DYN up to counter 0 at t = 0, then fed one frame `gap_s` later."""
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 0), now=0.0)
    return rx, rx.feed(_dyn(p, counter, vx), now=gap_s)


# --- payload conflicts -----------------------------------------------------------------------------
def test_every_frame_with_a_used_counter_and_other_bytes_is_one_conflict_within_eight_periods_only():
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 1, 25.0), now=0.0)
    assert rx.feed(_dyn(p, 1, 5.0), now=0.002) is None and rx.feed(_dyn(p, 1, 6.0), now=0.004) is None
    assert rx.rejected["conflict"] == 2 and rx.rejected_total == 2
    assert rx.stats()["conflicts"] == {"VEH_DYN": {"payload": 2}}
    window_s = integrity.CONFLICT_WINDOW_PERIODS * PERIOD
    late, p2 = Receiver(), Packer()
    assert late.feed(_dyn(p2, 1, 25.0), now=0.0)
    assert late.feed(_dyn(p2, 1, 5.0), now=window_s - 0.001) is None and late.rejected["conflict"] == 1
    later, p3 = Receiver(), Packer()
    assert later.feed(_dyn(p3, 1, 25.0), now=0.0)
    assert later.feed(_dyn(p3, 1, 5.0), now=window_s + 0.001) is not None          # the counter came back: a resync
    assert later.rejected["conflict"] == 0 and later.resyncs == 1


# --- the resync after a silence of the followed stream ------------------------------------------------
def test_after_a_gap_the_counter_may_have_advanced_by_one_up_to_the_periods_elapsed_plus_one():
    gap = 5 * PERIOD                                                # round(gap / period) + 1 = 6
    assert COUNTER_WINDOW_PERIODS * PERIOD < gap < 2 * COUNTER_WINDOW_PERIODS * PERIOD
    for counter in (1, 6):
        rx, got = _after_gap(counter, gap)
        assert got is not None and rx.resyncs == 1 and rx.rejected_total == 0, counter
    rx, got = _after_gap(7, gap)                                    # ahead of any periodic sender: a replay
    assert got is None and rx.rejected["counter_jump"] == 1 and rx.resyncs == 0


def test_a_frozen_frame_repeated_after_a_gap_is_not_taken_as_a_resync():
    rx, got = _after_gap(0, 5 * PERIOD)                             # the very frame accepted last, 5 periods on
    assert got is None and rx.rejected["counter_jump"] == 1 and rx.resyncs == 0 and rx.duplicates == 0


def test_after_twice_the_counter_window_any_counter_is_taken_and_not_at_exactly_that_gap():
    edge = 2 * COUNTER_WINDOW_PERIODS * PERIOD
    rx, got = _after_gap(12, edge)                                  # 12 > round(7) + 1
    assert got is None and rx.rejected["counter_jump"] == 1
    rx, got = _after_gap(12, edge + PERIOD)                         # one period later: any counter
    assert got is not None and rx.resyncs == 1 and rx.rejected_total == 0


def test_each_frame_refused_after_a_gap_is_one_counter_jump_and_the_reachable_one_resyncs_once():
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 0), now=0.0)
    assert rx.feed(_dyn(p, 9, 5.0), now=0.050) is None and rx.feed(_dyn(p, 10, 5.0), now=0.051) is None
    assert rx.rejected["counter_jump"] == 2 and rx.rejected_total == 2
    assert rx.feed(_dyn(p, 5), now=0.052) is not None and rx.resyncs == 1
    assert rx.latest("VEH_DYN")["vx"] == pytest.approx(25.0)


def test_a_copy_counts_as_a_duplicate_within_half_a_period_of_the_first_whenever_that_was():
    rx, p = Receiver(), Packer()
    t0 = 100.0                                                      # a receive clock far from zero
    assert rx.feed(_dyn(p, 3), now=t0)
    assert rx.feed(_dyn(p, 3), now=t0 + DUPLICATE_WITHIN_PERIODS * PERIOD - 0.001) is None
    assert rx.duplicates == 1 and rx.rejected_total == 0
    assert rx.feed(_dyn(p, 3), now=t0 + DUPLICATE_WITHIN_PERIODS * PERIOD + 0.001) is None
    assert rx.duplicates == 1 and rx.rejected["counter_repeated"] == 1


# --- the newcomer run (a receiver that fell behind sees no gap) ------------------------------------------
def test_refused_jumps_up_to_three_apart_make_a_run_and_four_apart_do_not():
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 0), now=0.0)
    assert rx.feed(_dyn(p, 5), now=0.001) is None and rx.feed(_dyn(p, 8), now=0.002) is None
    assert rx.feed(_dyn(p, 11), now=0.003) is not None and rx.resyncs == 1 and rx.rejected["counter_jump"] == 2
    apart, p2 = Receiver(), Packer()
    assert apart.feed(_dyn(p2, 0), now=0.0)
    assert not any(apart.feed(_dyn(p2, c), now=0.001 * i) for i, c in enumerate((5, 9, 13), start=1))
    assert apart.resyncs == 0 and apart.rejected["counter_jump"] == 3


def test_every_resync_to_a_newcomer_run_is_counted():
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 0), now=0.0)
    for run, start in enumerate((5, 12), start=1):
        results = [rx.feed(_dyn(p, start + i), now=0.001 * (start + i)) for i in range(RESYNC_JUMP_FRAMES)]
        assert [r is not None for r in results] == [False] * (RESYNC_JUMP_FRAMES - 1) + [True]
        assert rx.resyncs == run
    assert rx.rejected["counter_jump"] == 2 * (RESYNC_JUMP_FRAMES - 1) and rx.rejected["conflict"] == 0


def test_copies_of_the_frames_after_a_loss_still_resync_after_three_counters():
    """The ECU sends every command frame twice (dbc.messages.COMMAND_COPIES): a copy of a refused jump is
    no new evidence and must not restart the run, or a command stream never resyncs this way."""
    packer, rx = Packer(), Receiver(accept=messages.COMMAND_MESSAGES)
    got = [rx.feed(f, now=0.0) for f in messages.transmitted_command_frames(packer, messages.Command(0, 0.0, (0.0,) * 4))]
    assert all(got[i] is not None for i in (0, 2))                  # the first of each pair; the copies are duplicates
    t = 0.001
    for k in (5, 6, 7):                                             # cycles 1..4 lost in the receiver's buffer
        accepted = []
        for f in messages.transmitted_command_frames(packer, messages.Command(k, 0.0, (0.0,) * 4)):
            accepted.append(rx.feed(f, now=t) is not None)
            t += 0.0001
        assert accepted == ([False] * 4 if k < 7 else [True, False, True, False]), k
    assert rx.resyncs == 2 and rx.rejected["conflict"] == 0                      # brake and steer stream
    assert rx.rejected["counter_jump"] == 2 * 4 and rx.duplicates == 2 * 2          # cycles 5, 6 refused; 0, 7 copied


def test_every_refused_jump_and_each_copy_of_it_counts_towards_the_counter_fail_limit():
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 0), now=0.0)
    refused = (5, 5, 9, 9, 13)                                      # 4 apart: never a run, copies of each
    assert RX_COUNTER_FAIL_LIMIT == len(refused)
    valid = []
    for i, counter in enumerate(refused, start=1):
        assert rx.feed(_dyn(p, counter), now=0.0001 * i) is None
        valid.append(rx.is_valid("VEH_DYN", now=0.001))
    assert valid == [True] * (RX_COUNTER_FAIL_LIMIT - 1) + [False] and rx.rejected["counter_jump"] == len(refused)

def test_after_a_divergence_a_newcomer_frame_right_behind_it_is_a_jump_not_a_second_divergence():
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 0), now=0.0)
    assert rx.feed(_dyn(p, 6, 5.0), now=0.005) is None                          # a jump
    assert rx.feed(_dyn(p, 1), now=0.010) is not None                           # the followed stream goes on
    assert rx.feed(_dyn(p, 7, 5.0), now=0.015) is None                          # follows the jump: divergence
    assert rx.feed(_dyn(p, 8, 5.0), now=0.016) is None                          # nothing followed between
    assert rx.rejected["conflict"] == 1 and rx.rejected["counter_jump"] == 2
    assert rx.stats()["conflicts"] == {"VEH_DYN": {"divergence": 1}}


def test_after_a_divergence_the_newcomer_needs_a_whole_new_run_once_the_conflict_is_over():
    """SCN_INFO (100 ms): its counter window (350 ms) outlasts the conflict's clear time (200 ms), so
    the newcomer rule, not the gap rule, decides after the conflict is over: three frames in a row."""
    rx, p = Receiver(), Packer()
    assert rx.feed(_scn(p, 0), now=0.0)
    assert rx.feed(_scn(p, 6, 2), now=0.01) is None                             # a jump
    assert rx.feed(_scn(p, 1), now=SCN_PERIOD) is not None
    assert rx.feed(_scn(p, 7, 2), now=SCN_PERIOD + 0.01) is None                # divergence: the run is 1 again
    t = SCN_PERIOD + 0.01 + integrity.CONFLICT_CLEAR_S + 0.01                   # the conflict is over
    assert rx.conflict(t) is None
    assert rx.feed(_scn(p, 8, 2), now=t) is None                                # run 2 of 3
    assert rx.feed(_scn(p, 9, 2), now=t + 0.001) is not None and rx.resyncs == 1
    assert rx.rejected["conflict"] == 1 and rx.rejected["counter_jump"] == 2


def test_a_conflict_on_another_message_does_not_hold_back_a_newcomer_run():
    rx, p = Receiver(), Packer()
    assert rx.feed(_dyn(p, 1), now=0.0) and rx.feed(_dyn(p, 1, 5.0), now=0.001) is None      # VEH_DYN: conflict
    assert rx.conflict(0.002, ("VEH_DYN",)) is not None
    assert rx.feed(_time(p, 0), now=0.002)
    results = [rx.feed(_time(p, 5 + i), now=0.003 + 0.001 * i) is not None for i in range(RESYNC_JUMP_FRAMES)]
    assert results == [False] * (RESYNC_JUMP_FRAMES - 1) + [True] and rx.resyncs == 1


# --- the gate's trusted chain --------------------------------------------------------------------------
def _cmd(k):
    return messages.Command(k % CYCLE_MODULO, 0.0, (0.0,) * 4)


def test_under_a_conflict_only_the_next_one_to_three_cycles_of_the_trusted_chain_pass():
    gate = SafetyGate()
    assert gate.offer(_cmd(100), 0.0)
    assert not gate.offer(_cmd(100), 0.001, conflict=True)                      # a repeat of the trusted cycle
    assert not gate.offer(_cmd(100 + GATE_COMMAND_TIMEOUT_CYCLES + 1), 0.002, conflict=True)   # too far ahead
    assert gate.rejected["conflict"] == 2 and gate.rejected["out_of_order"] == 0
    assert gate.offer(_cmd(100 + GATE_COMMAND_TIMEOUT_CYCLES), 0.003, conflict=True)         # two cycles lost
    wrap = SafetyGate()
    assert wrap.offer(_cmd(CYCLE_MODULO - 1), 0.0) and wrap.offer(_cmd(0), ECU_CYCLE_S, conflict=True)


def _jumped_gate():
    """A gate that trusted cycles 0..4, then took a forward jump to 21 (no conflict yet)."""
    gate = SafetyGate()
    for k in range(5):
        assert gate.offer(_cmd(k), k * ECU_CYCLE_S)
    assert gate.offer(_cmd(21), 5 * ECU_CYCLE_S)
    return gate


def test_a_conflict_restarts_the_count_a_jumped_chain_needs_to_be_trusted():
    gate = _jumped_gate()
    assert not gate.offer(_cmd(22), 6 * ECU_CYCLE_S, conflict=True)             # not the trusted chain
    for i in range(GATE_TRUST_COMMANDS - 1):                                    # one short of being trusted
        assert gate.offer(_cmd(23 + i), (7 + i) * ECU_CYCLE_S)
    k = 23 + GATE_TRUST_COMMANDS - 1
    assert not gate.offer(_cmd(k), 0.6, conflict=True) and gate.rejected["conflict"] == 2
    for i in range(GATE_TRUST_COMMANDS):                                        # the count starts again
        assert gate.offer(_cmd(k + 1 + i), 0.6 + (1 + i) * ECU_CYCLE_S)
    assert gate.offer(_cmd(k + 1 + GATE_TRUST_COMMANDS), 1.0, conflict=True)    # now trusted


def test_forward_jumps_in_a_row_never_become_the_trusted_chain():
    gate = SafetyGate()
    assert gate.offer(_cmd(0), 0.0)
    for i in range(1, 2 * GATE_TRUST_COMMANDS):
        assert gate.offer(_cmd(50 * i), i * ECU_CYCLE_S)                        # each one a jump, allowed
    last = 50 * (2 * GATE_TRUST_COMMANDS - 1)
    assert not gate.offer(_cmd(last + 1), 1.0, conflict=True) and gate.rejected["conflict"] == 1


def test_the_plant_step_just_before_its_32_bit_wrap_is_inside_its_range():
    """At 2^32 - 1 the range check's 1e-9 allowance is below the float resolution: the edge itself must pass."""
    rx, p = Receiver(), Packer()
    last = 2 ** 32 - 1
    got = rx.feed(_time(p, 0, step=last), now=0.0)
    assert got is not None and got[1]["plant_step"] == last and rx.rejected["range"] == 0
    assert rx.feed(_time(p, 1, step=last + 1), now=PERIOD)[1]["plant_step"] == 0        # and wraps to 0

# --- a DBC (--dbc) with an unprotected message and an event message (no GenMsgCycleTime) ---------------
_EVENT_DBC = """VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 16 EVENT_E2E: 8 A
 SG_ value : 0|8@1+ (1,0) [0|255] "" B
 SG_ alive_counter : 52|4@1+ (1,0) [0|15] "" B
 SG_ crc8 : 56|8@1+ (1,0) [0|255] "" B

BO_ 17 PLAIN: 2 A
 SG_ level : 0|8@1+ (1,0) [0|100] "" B

BA_DEF_ BO_ "E2EDataID" INT 0 65535;
BA_DEF_DEF_ "E2EDataID" 0;
BA_ "E2EDataID" BO_ 16 16;
"""


def test_without_a_counter_or_a_period_the_receiver_applies_no_counter_or_time_rule(tmp_path):
    from dbc.codec import Contract
    path = tmp_path / "event.dbc"
    path.write_text(_EVENT_DBC)
    contract = Contract(path)
    rx, p = Receiver(contract), Packer(contract)
    assert rx.feed(p.pack("PLAIN", {"level": 7}), now=0.0) == ("PLAIN", {"level": 7}, None)   # no counter
    assert rx.feed(p.pack("PLAIN", {"level": 7}), now=0.0) is not None and rx.lost_frames == 0
    assert rx.feed(p.pack("EVENT_E2E", {"value": 1}, counter=1), now=0.0) is not None
    assert rx.is_valid("PLAIN", now=1e6) and rx.is_valid("EVENT_E2E", now=1e6)   # events never go stale
    # no period: no duplicate window and no conflict window, a counter repeated later is a repeated counter
    assert rx.feed(p.pack("EVENT_E2E", {"value": 1}, counter=1), now=0.3) is None
    assert rx.feed(p.pack("EVENT_E2E", {"value": 2}, counter=1), now=0.5) is None
    assert rx.rejected["counter_repeated"] == 2 and rx.rejected["conflict"] == 0 and rx.duplicates == 0
