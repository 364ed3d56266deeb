"""Pack/unpack round trips and every receive check, with recovery."""

import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc import e2e, messages
from dbc.codec import Packer, Receiver, load_contract

CONTRACT = load_contract()
NAMES = sorted(CONTRACT.specs)


def _value_strategy(signal):
    lo, hi = signal.minimum, signal.maximum
    raw = st.integers(min_value=math.ceil((lo - signal.offset) / signal.scale - 1e-9),
                      max_value=math.floor((hi - signal.offset) / signal.scale + 1e-9))
    return raw.map(lambda r: r * signal.scale + signal.offset)


@st.composite
def message_values(draw):
    name = draw(st.sampled_from(NAMES))
    message = CONTRACT.spec(name).db_message
    values = {s.name: draw(_value_strategy(s)) for s in message.signals if s.name not in ("alive_counter", "crc8")}
    return name, values


@settings(max_examples=300, deadline=None)
@given(message_values(), st.integers(0, 15))
def test_round_trip_every_message_across_its_ranges(item, counter):
    name, values = item
    frame = Packer(CONTRACT).pack(name, values, counter=counter)
    accepted = Receiver(CONTRACT).feed(frame, now=0.0)
    assert accepted is not None
    got_name, decoded, got_counter = accepted
    assert got_name == name and got_counter == counter
    for key, value in values.items():
        signal = CONTRACT.spec(name).db_message.get_signal_by_name(key)
        assert decoded[key] == pytest.approx(value, abs=signal.scale * 0.51)


def _frames(n, start=0):
    packer = Packer(CONTRACT)
    return [packer.pack("ECU_STEER_CMD", {"road_wheel_angle_cmd": 0.01 * (i % 5), "ecu_cycle": i}, counter=(start + i) % 16)
            for i in range(n)]


def test_bad_crc_is_rejected_and_values_are_kept_from_good_frames():
    rx = Receiver(CONTRACT)
    good = _frames(3)
    assert rx.feed(good[0], now=0.0)
    corrupt = can.Message(arbitration_id=good[1].arbitration_id, data=bytearray(good[1].data), is_extended_id=False)
    corrupt.data[0] ^= 0x01
    assert rx.feed(corrupt, now=0.01) is None
    assert rx.rejected["crc"] == 1
    assert rx.latest("ECU_STEER_CMD")["ecu_cycle"] == 0      # nothing taken from the bad frame
    assert rx.feed(good[1], now=0.02)                          # recovers on the next good frame
    assert rx.latest("ECU_STEER_CMD")["ecu_cycle"] == 1


def test_repeated_counter_is_stale_and_a_jump_does_not_switch_streams():
    rx = Receiver(CONTRACT)
    frames = _frames(12)
    assert rx.feed(frames[0], now=0)
    assert rx.feed(frames[0], now=0) is None                    # an immediate identical copy: a duplicate
    assert rx.duplicates == 1 and rx.rejected_total == 0
    assert rx.feed(frames[0], now=0.035) is None                # the same frame a period later: a frozen sender
    assert rx.rejected["counter_repeated"] == 1
    assert rx.feed(frames[2], now=0.04)                        # one lost frame is tolerated
    assert rx.lost_frames == 1
    assert rx.feed(frames[9], now=0.04) is None                # jump of 7: wrong sequence, refused ...
    assert rx.rejected["counter_jump"] == 1
    assert rx.feed(frames[3], now=0.05)                        # ... and the followed stream goes on (#12: no switch)


def test_in_lockstep_a_late_identical_copy_is_still_a_copy_and_a_changed_frame_is_not():
    """Wall time says nothing of a lockstep sender's sequence (a loaded machine held the ECU's second
    command copy back 86 ms): an identical copy is a duplicate however late; a different payload
    with the same counter is still refused."""
    rx = Receiver(CONTRACT, lockstep=True)
    frames = _frames(3)
    assert rx.feed(frames[0], now=0.0)
    assert rx.feed(frames[0], now=0.086) is None and rx.duplicates == 1 and rx.rejected_total == 0
    changed = can.Message(arbitration_id=frames[0].arbitration_id, data=bytearray(frames[0].data), is_extended_id=False)
    changed.data[0] ^= 0x01
    assert rx.feed(changed, now=0.09) is None and rx.rejected_total == 1      # a bad CRC or a repeat: not a copy
    assert rx.feed(frames[1], now=0.1)


def test_counter_hysteresis_invalidates_and_recovers():
    rx = Receiver(CONTRACT)
    frame = _frames(1)[0]
    rx.feed(frame, now=0.0)
    for _ in range(6):
        rx.feed(frame, now=0.02)                               # a sender stuck on one counter (not a prompt copy)
    assert not rx.is_valid("ECU_STEER_CMD", now=0.0)
    for f in _frames(5, start=1):
        rx.feed(f, now=0.0)
    assert rx.is_valid("ECU_STEER_CMD", now=0.0)


def test_dlc_range_and_unknown_id_are_counted():
    rx = Receiver(CONTRACT)
    good = _frames(1)[0]
    short = can.Message(arbitration_id=good.arbitration_id, data=good.data[:6], is_extended_id=False)
    assert rx.feed(short, now=0) is None and rx.rejected["dlc"] == 1
    assert rx.feed(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False), now=0) is None
    assert rx.rejected["unknown_id"] == 1
    # a raw value beyond the signal's physical maximum, with a valid CRC: range check
    spec = CONTRACT.spec("ECU_BRAKE_CMD")
    data = bytearray(8)
    data[0], data[1] = 0xFF, 0x0F                               # brake_torque_cmd_fl raw 4095 -> 4914 N m > 4900
    e2e.protect(spec.data_id, data)
    assert rx.feed(can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False), now=0) is None
    assert rx.rejected["range"] == 1


def test_freshness_timeout_comes_from_the_dbc_cycle_time():
    rx = Receiver(CONTRACT)
    rx.feed(_frames(1)[0], now=10.0)
    cycle = CONTRACT.spec("ECU_STEER_CMD").cycle_time_s
    assert rx.is_valid("ECU_STEER_CMD", now=10.0 + 9.9 * cycle)
    assert not rx.is_valid("ECU_STEER_CMD", now=10.0 + 10.1 * cycle)
    assert rx.is_valid("ECU_STEER_CMD", now=10.0 + 2.9 * cycle, timeout_multiple=3)
    assert not rx.is_valid("VEH_DYN", now=10.0)                # never received


def test_packer_refuses_non_finite_and_out_of_range_and_saturates_on_request():
    packer = Packer(CONTRACT)
    with pytest.raises(ValueError, match="non-finite"):
        packer.pack("ECU_STEER_CMD", {"road_wheel_angle_cmd": float("nan"), "ecu_cycle": 0})
    with pytest.raises(ValueError, match="outside"):
        packer.pack("ECU_STEER_CMD", {"road_wheel_angle_cmd": 1.0, "ecu_cycle": 0})
    frame = packer.pack("ECU_STEER_CMD", {"road_wheel_angle_cmd": 1.0, "ecu_cycle": 0}, saturate=True)
    assert Receiver(CONTRACT).feed(frame, now=0)[1]["road_wheel_angle_cmd"] == pytest.approx(0.3, abs=1e-5)


def test_packer_advances_counter_per_message():
    packer = Packer(CONTRACT)
    counters = [packer.pack("ECU_STEER_CMD", {"road_wheel_angle_cmd": 0, "ecu_cycle": 0}).data[6] >> 4 for _ in range(18)]
    assert counters == [i % 16 for i in range(18)]


def test_state_group_assembles_only_consistent_samples():
    from dbc.contract import VehicleState
    packer, rx, asm = Packer(CONTRACT), Receiver(CONTRACT), messages.state_assembler()
    state = VehicleState(7, 0.007, 25.0, 0.1, 0.05, 0.01, 12.3, 0.4, 0.01, (100.0, 100.0, 50.0, 50.0),
                         (80.0, 80.0, 80.5, 80.5), -0.5, 1.2, 300.0)
    first, second = messages.state_frames(packer, state, 0.001, 3), messages.state_frames(packer, state, 0.001, 4)
    mixed = first[:3] + second[3:]
    assert all(asm.feed(*rx.feed(f, now=0)) is None for f in mixed)    # never mixes two samples
    out = [asm.feed(*rx.feed(f, now=0)) for f in second[:3]]
    assert out[-1] == VehicleState(7, 0.007, 25.0, 0.1, 0.05, 0.01, 12.3, 0.4, 0.01, (99.6, 99.6, 50.0, 50.0),
                                   (80.0, 80.0, 80.5, 80.5), -0.5, 1.2, 300.0)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0xFFFF), st.binary(min_size=8, max_size=8))
def test_table_crc_equals_the_library_crc8_sae_j1850(data_id, payload):
    from crccheck.crc import Crc8SaeJ1850
    expected = Crc8SaeJ1850.calc(bytes((data_id & 0xFF, data_id >> 8)) + payload[:7])
    assert e2e.crc8(data_id, payload) == expected
