"""Boundaries and counts of the safety code (plant/gate.py, the receive checks of dbc/codec.py,
dbc/e2e.py), written against the mutants `tools/mutation.sh` (mutmut) found alive: each test
pins an edge a wrong operator or constant would move."""

import can
import pytest

from dbc import e2e, messages
from dbc.codec import COUNTER_WINDOW_PERIODS, DUPLICATE_WITHIN_PERIODS, REJECT_KINDS, Packer, Receiver, load_contract
from dbc.limits import (
    BRAKE_TORQUE_MAX_NM,
    BRAKE_TORQUE_RATE_MAX_FRONT_NMPS,
    ECU_CYCLE_S,
    GATE_ANGLE_MARGIN_RAD,
    GATE_BRAKE_RELEASE_NMPS,
    GATE_COMMAND_TIMEOUT_CYCLES,
    GATE_RATE_MARGIN,
    ROAD_WHEEL_ANGLE_MAX_RAD,
    ROAD_WHEEL_RATE_MAX_RADPS,
    RX_COUNTER_FAIL_LIMIT,
)
from plant.gate import GATE_BRAKE_OFFSET_NM, GATE_REJECT_KINDS, SafetyGate

C = load_contract()
STEER = C.spec("ECU_STEER_CMD")


def _steer(k, angle=0.0):
    return Packer().pack("ECU_STEER_CMD", {"road_wheel_angle_cmd": angle, "ecu_cycle": k}, counter=k % 16)


def _raw_steer(angle, counter=0):
    """An E2E-valid frame whose angle may be outside the signal's range."""
    data = bytearray(STEER.db_message.encode({"road_wheel_angle_cmd": angle, "ecu_cycle": 1, "alive_counter": counter,
                                              "crc8": 0}, scaling=True, strict=False))
    e2e.protect(STEER.data_id, data)
    return can.Message(arbitration_id=STEER.frame_id, data=data, is_extended_id=False)


# --- e2e -----------------------------------------------------------------------------------------
def test_crc_table_is_rebuilt_identically_and_short_frames_fail_the_check():
    assert e2e._crc8_table(e2e.J1850_POLY) == e2e._TABLE
    assert e2e._TABLE[1] == e2e.J1850_POLY and e2e._TABLE[0] == 0
    assert len(e2e._TABLE) == 256 and all(isinstance(v, int) for v in e2e._TABLE)
    frame = bytes(_steer(1).data)
    assert e2e.check(STEER.data_id, frame) and not e2e.check(STEER.data_id, frame[:7])


# --- receiver ------------------------------------------------------------------------------------
def test_every_kind_of_bad_frame_is_refused_and_counted_one_by_one():
    rx = Receiver(accept=("ECU_STEER_CMD",))
    assert rx.stats()["rejected"] == {kind: 0 for kind in REJECT_KINDS}      # every kind reported, also at 0
    good = _steer(1)
    for kw in ({"is_extended_id": True}, {"is_remote_frame": True}, {"is_error_frame": True}):
        frame = can.Message(arbitration_id=STEER.frame_id, data=good.data, **{"is_extended_id": False, **kw})
        assert rx.feed(frame, now=0.0) is None
    other = Packer().pack("ECU_BRAKE_CMD", {f"brake_torque_cmd_{w}": 0.0 for w in ("fl", "fr", "rl", "rr")})
    assert rx.feed(other, now=0.0) is None                     # a known message this receiver does not take
    assert rx.rejected["unknown_id"] == 4
    short = can.Message(arbitration_id=STEER.frame_id, data=bytes(good.data), dlc=7, is_extended_id=False)
    short.dlc = 7
    assert rx.feed(short, now=0.0) is None
    assert rx.feed(can.Message(arbitration_id=STEER.frame_id, data=bytes(good.data)[:7], is_extended_id=False), now=0.0) is None
    assert rx.rejected["dlc"] == 2
    bad = bytearray(good.data)
    bad[0] ^= 1
    for _ in range(2):
        assert rx.feed(can.Message(arbitration_id=STEER.frame_id, data=bad, is_extended_id=False), now=0.0) is None
    assert rx.rejected["crc"] == 2
    assert rx.feed(good, now=0.0) is not None and rx.feed(good, now=0.0) is None            # a prompt copy: duplicate
    assert rx.duplicates == 1 and rx.rejected["counter_repeated"] == 0
    edge = DUPLICATE_WITHIN_PERIODS * STEER.cycle_time_s
    assert rx.feed(good, now=edge) is None and rx.duplicates == 2                           # the edge: still a copy
    assert rx.feed(good, now=edge + 1e-6) is None and rx.feed(good, now=0.02) is None       # later: a frozen sender
    assert rx.rejected["counter_repeated"] == 2
    assert rx.feed(_steer(6), now=0.0) is None and rx.feed(_steer(12), now=0.0) is None     # jumps of 5 and 11
    assert rx.rejected["counter_jump"] == 2 and rx.rejected["conflict"] == 0              # 12 does not follow 6
    assert rx.feed(_steer(3), now=0.0) is not None and rx.feed(_steer(5), now=0.0) is not None   # 1 lost each
    assert rx.lost_frames == 2
    for _ in range(2):
        assert rx.feed(_raw_steer(0.3 + 2e-5, counter=6), now=0.0) is None                  # 2 LSB above the range
    assert rx.rejected["range"] == 2
    assert rx.feed(_raw_steer(-0.3 - 2e-5, counter=6), now=0.0) is None                     # 2 LSB below it
    rx.rejected["range"] -= 1
    assert rx.stats() == {"rejected": dict(rx.rejected), "rejected_total": 14, "lost_frames": 2, "resyncs": 0,
                          "duplicates": 2, "conflicts": {}, "intruders": {}, "rhythm_reanchors": 0, "accepted": {"ECU_STEER_CMD": 3}}


def test_range_edges_are_inside_and_the_clock_is_used_when_no_time_is_given():
    t = [5.0]
    rx = Receiver(accept=("ECU_STEER_CMD",), clock=lambda: t[0])
    assert rx.feed(_raw_steer(0.3, counter=1)) is not None            # exactly the maximum
    assert rx.feed(_raw_steer(-0.3, counter=2)) is not None           # exactly the minimum
    t[0] = 5.5
    assert rx.age_s("ECU_STEER_CMD") == pytest.approx(0.5)
    assert rx.age_s("ECU_STEER_CMD", now=6.0) == pytest.approx(1.0)
    limit = 10 * STEER.cycle_time_s
    rx.feed(_raw_steer(0.0, counter=3), now=0.0)
    assert rx.is_valid("ECU_STEER_CMD", now=limit)                    # exactly 10 periods old: still valid
    assert Receiver(accept=("ECU_STEER_CMD",)).accept == {"ECU_STEER_CMD"}
    assert Receiver().accept == set(C.specs)


def test_counter_window_edge_and_the_counter_fail_hysteresis():
    rx = Receiver(accept=("ECU_STEER_CMD",))
    assert rx.feed(_steer(0), now=0.0)
    edge = COUNTER_WINDOW_PERIODS * STEER.cycle_time_s
    assert rx.feed(_steer(5), now=edge) is None                       # exactly the window: no resync yet
    rx = Receiver(accept=("ECU_STEER_CMD",))
    rx.feed(_steer(0), now=0.0)
    assert rx.feed(_steer(3), now=0.0) is not None                    # delta 3 is the largest accepted
    for _ in range(RX_COUNTER_FAIL_LIMIT - 1):
        rx.feed(_steer(3), now=0.02)                                  # repeats (later than a prompt copy)
    assert rx.is_valid("ECU_STEER_CMD", now=0.0)                      # 4 repeats: still valid
    rx.feed(_steer(3), now=0.02)
    assert not rx.is_valid("ECU_STEER_CMD", now=0.0)                  # the 5th: invalid
    rx.feed(_steer(4), now=0.0)
    assert rx.is_valid("ECU_STEER_CMD", now=0.0)                      # one good frame: 4 again
    rx.feed(_steer(4), now=0.02)
    assert not rx.is_valid("ECU_STEER_CMD", now=0.0)
    for k in range(5, 15):
        rx.feed(_steer(k), now=0.0)                                   # back to 0
    for _ in range(RX_COUNTER_FAIL_LIMIT - 1):
        rx.feed(_steer(14), now=0.02)
    assert rx.is_valid("ECU_STEER_CMD", now=0.0)
    rx = Receiver(accept=("ECU_STEER_CMD",))
    k = 0
    rx.feed(_steer(k), now=0.0)
    for _ in range(RX_COUNTER_FAIL_LIMIT - 1):
        k += 5
        rx.feed(_steer(k), now=0.0)                                   # wrong sequences count like repeats
    assert rx.is_valid("ECU_STEER_CMD", now=0.0)
    rx.feed(_steer(k + 5), now=0.0)
    assert not rx.is_valid("ECU_STEER_CMD", now=0.0)


# --- gate ----------------------------------------------------------------------------------------
def _cmd(k, angle=0.0, brakes=(0.0, 0.0, 0.0, 0.0)):
    return messages.Command(k, angle, tuple(brakes))


def test_gate_starts_released_of_nothing_and_reports_exactly_what_it_did():
    gate = SafetyGate()
    assert gate.brake_nm == [0.0] * 4 and gate.angle_rad == 0.0
    assert gate.released is False and gate.commands_allowed is False
    gate.tick(10.0, 1.0)                                  # no command yet: nothing to time out
    assert gate.released is False
    assert gate.stats() == {"accepted": 0, "rejected": {k: 0 for k in GATE_REJECT_KINDS}, "rejected_total": 0, "timeouts": 0,
                            "released": False, "resyncs": 0, "release_times_s": []}
    assert gate.offer(_cmd(1), now_s=0.0)
    assert gate.commands_allowed is True and gate.released is False
    gate.tick(1.0, 0.002)
    assert gate.released is True and gate.commands_allowed is False
    assert gate.stats()["release_times_s"] == [1.0] and gate.stats()["timeouts"] == 1
    for i in range(101):
        gate.release_times_s.append(2.0 + i * 1.2345678e-3)
    assert len(gate.stats()["release_times_s"]) == 100 and gate.stats()["release_times_s"][2] == round(2.0 + 1.2345678e-3, 6)
    for _ in range(GATE_APPLIED_CHECK):
        gate.note_applied((1.0, 2.0, 3.0, 4.0))
    assert len(gate._applied) == 8


GATE_APPLIED_CHECK = 20


def test_gate_cycle_order_wraps_and_takes_any_forward_jump_up_to_half_the_range():
    gate = SafetyGate()
    assert gate.offer(_cmd(65535), now_s=0.0) and gate.offer(_cmd(0), now_s=0.035)   # wraps forward
    assert gate.offer(_cmd(32768), now_s=0.07)                                    # exactly half: forward
    assert gate.offer(_cmd(32768 + 30000), now_s=0.105)
    assert not gate.offer(_cmd(32768 + 30000 - 1), now_s=0.14)                    # one back
    assert gate.rejected["out_of_order"] == 1
    gate = SafetyGate()
    gate.offer(_cmd(100), now_s=0.0)
    for n, k in enumerate((10, 11, 12, 13, 20, 21, 22)):
        gate.offer(_cmd(k + (0 if n < 4 else 200)), now_s=0.035 * (n + 1))
    assert gate.resyncs == 1                                                      # 10, 11, 12 followed; 13 in order
    gate2 = SafetyGate()
    gate2.offer(_cmd(100), now_s=0.0)
    for n, k in enumerate((10, 11, 12, 200, 13, 14, 15)):
        gate2.offer(_cmd(k), now_s=0.035 * (n + 1))
    assert gate2.resyncs == 2 and gate2.rejected["out_of_order"] == 4
    assert not gate2.offer(_cmd(4), now_s=1.0) and gate2.rejected["out_of_order"] == 5   # after a resync: still judged


def test_gate_limits_are_inclusive_at_their_edges_and_counted():
    gate = SafetyGate()
    limit = ROAD_WHEEL_ANGLE_MAX_RAD + GATE_ANGLE_MARGIN_RAD
    gate.angle_rad = limit
    assert gate.offer(_cmd(1, limit), now_s=0.0)                       # exactly the limit
    gate.angle_rad = ROAD_WHEEL_ANGLE_MAX_RAD
    assert gate.offer(_cmd(2, ROAD_WHEEL_ANGLE_MAX_RAD + 0.5 * GATE_ANGLE_MARGIN_RAD), now_s=0.035)   # inside the margin
    for k in (3, 4):
        assert not gate.offer(_cmd(k, limit + 1e-4), now_s=0.035 * k)
    assert gate.rejected["angle_limit"] == 2
    gate = SafetyGate()
    top = [t * 1.001 for t in BRAKE_TORQUE_MAX_NM]
    gate.brake_nm = list(top)
    assert gate.offer(_cmd(1, 0.0, top), now_s=0.0)                    # exactly the limit with its tolerance
    for k in (2, 3):
        assert not gate.offer(_cmd(k, 0.0, (-1.0, 0.0, 0.0, 0.0)), now_s=0.035 * k)      # negative torque
    assert not gate.offer(_cmd(4, 0.0, (BRAKE_TORQUE_MAX_NM[0] * 1.01, 0.0, 0.0, 0.0)), now_s=0.14)
    assert gate.rejected["brake_limit"] == 3 and gate.brake_nm == top


def test_gate_rate_edges_angle_and_brake():
    dt = ECU_CYCLE_S
    step = ROAD_WHEEL_RATE_MAX_RADPS * dt * GATE_RATE_MARGIN
    gate = SafetyGate()
    assert gate.offer(_cmd(1), now_s=0.0)
    assert gate.offer(_cmd(2, step + GATE_ANGLE_MARGIN_RAD / 10), now_s=dt)               # exactly the edge
    a = gate.angle_rad
    assert gate.offer(_cmd(3, a + step + 0.95 * GATE_ANGLE_MARGIN_RAD / 10), now_s=2 * dt)  # inside the allowance
    a = gate.angle_rad
    assert gate.offer(_cmd(4, a + 1.2 * ROAD_WHEEL_RATE_MAX_RADPS * dt), now_s=3 * dt)      # within the 1.25 margin
    for k in (5, 6):
        assert not gate.offer(_cmd(k, gate.angle_rad + step + GATE_ANGLE_MARGIN_RAD / 10 + 1e-4), now_s=4 * dt)
    assert gate.rejected["angle_rate"] == 2
    gate = SafetyGate()
    assert gate.offer(_cmd(1), now_s=0.0)
    brake = BRAKE_TORQUE_RATE_MAX_FRONT_NMPS * dt * GATE_RATE_MARGIN
    assert gate.offer(_cmd(2, 0.0, (brake + GATE_BRAKE_OFFSET_NM, 0.0, 0.0, 0.0)), now_s=dt)       # exactly the edge
    b = gate.brake_nm[0]
    assert gate.offer(_cmd(3, 0.0, (b + brake + 0.9 * GATE_BRAKE_OFFSET_NM, 0.0, 0.0, 0.0)), now_s=2 * dt)
    for k in (4, 5):
        assert not gate.offer(_cmd(k, 0.0, (gate.brake_nm[0] + brake + GATE_BRAKE_OFFSET_NM + 1.0, 0.0, 0.0, 0.0)),
                              now_s=3 * dt)
    assert gate.rejected["brake_rate"] == 2


def test_gate_stale_edge_timeout_edge_and_release_ramp():
    timeout = GATE_COMMAND_TIMEOUT_CYCLES * ECU_CYCLE_S
    gate = SafetyGate()
    assert gate.offer(_cmd(1), now_s=timeout, received_at_s=0.0)           # exactly the timeout old: taken
    for k in (2, 3):
        assert not gate.offer(_cmd(k), now_s=1.0 + timeout + 1e-6, received_at_s=1.0)
    assert gate.rejected["stale"] == 2
    gate = SafetyGate()
    gate.brake_nm = [1000.0] * 4
    gate.offer(_cmd(1, 0.0, (1000.0,) * 4), now_s=0.0)
    gate.tick(timeout, 0.002)
    assert not gate.released                                               # exactly the timeout: not yet
    gate.tick(timeout + 0.002, 0.002)
    assert gate.released and gate.brake_nm == [pytest.approx(1000.0 - GATE_BRAKE_RELEASE_NMPS * 0.002)] * 4
    gate.release(5.0)
    assert gate.commands_allowed is False and gate.timeouts == 1
