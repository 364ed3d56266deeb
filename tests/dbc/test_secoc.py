"""The SecOC-style profile (dbc/secoc.py): MAC, freshness window, replay, key files."""

import os

import can
import pytest

from dbc import messages, secoc
from dbc.codec import Packer, Receiver, load_contract
from dbc.contract import VehicleState

KEY = bytes(range(16))
C = load_contract()


def _state(step, x=10.0):
    return VehicleState(plant_step=step, sim_time_s=step * 1e-3, vx_mps=25.0, vy_mps=0.0, yaw_rate_radps=0.0, yaw_rad=0.0,
                        x_m=x, y_m=0.0, road_wheel_angle_rad=0.0, ax_mps2=0.0, ay_mps2=0.0, drive_torque_nm=100.0,
                        brake_torque_nm=(0.0,) * 4, wheel_speed_radps=(80.0,) * 4)


def _signed_packer(key=KEY):
    return Packer(signer=secoc.Signer(key))


def _sample(packer, n, x=10.0):
    return messages.state_frames(packer, _state(10 * n, x), 1e-3, n % 16, freshness=n)


def _feed_all(sec, frames):
    out = []
    for f in frames:
        out += sec.feed(f)
    return out


def test_groups_come_from_the_dbc():
    g = secoc.groups()
    assert g["VEH_AUTH"] == messages.STATE_MESSAGES
    assert g["ECU_CMD_AUTH"] == messages.COMMAND_MESSAGES
    assert g["SCN_AUTH"] == messages.SCENARIO_MESSAGES and g["PLANT_STATUS_AUTH"] == ("PLANT_STATUS",)


def test_authenticator_frame_decodes_with_cantools_and_passes_e2e():
    frames = _sample(_signed_packer(), 5)
    assert len(frames) == 7 and frames[-1].arbitration_id == C.spec("VEH_AUTH").frame_id
    values = C.decode_raw(frames[-1].arbitration_id, frames[-1].data)
    assert values["freshness"] == 5 and values["alive_counter"] == 5
    rx = Receiver(accept=("VEH_AUTH",))
    assert rx.feed(frames[-1]) is not None          # CRC and layout as the DBC says


def test_verified_sample_passes_in_order_and_unsigned_is_held():
    sec = secoc.SecureInput(KEY, ("VEH_AUTH",))
    frames = _sample(_signed_packer(), 1)
    assert _feed_all(sec, frames[:-1]) == []         # held until the authenticator
    out = sec.feed(frames[-1])
    assert [f.arbitration_id for f in out] == [f.arbitration_id for f in frames[:-1]]
    assert sec.verified["VEH_AUTH"] == 1 and sec.failures_total == 0
    unsigned = messages.state_frames(Packer(signer=None), _state(20), 1e-3, 2)
    assert _feed_all(sec, unsigned) == []            # no authenticator: nothing passes


def test_forged_payload_wrong_key_and_replay_are_refused():
    packer = _signed_packer()
    sec = secoc.SecureInput(KEY, ("VEH_AUTH",))
    s1, s2 = _sample(packer, 1), _sample(packer, 2)
    assert _feed_all(sec, s1)
    forged = [can.Message(arbitration_id=f.arbitration_id, data=bytes(f.data), is_extended_id=False) for f in s2]
    honest = _sample(Packer(signer=None), 2, x=-20.0)          # payload changed, E2E valid
    forged[2] = honest[2]
    assert _feed_all(sec, forged) == [] and sec.failures["mac"] == 1
    other = _sample(_signed_packer(bytes(16)), 3)              # another key
    assert _feed_all(sec, other) == [] and sec.failures["mac"] == 2
    assert _feed_all(sec, s1) == [] and sec.failures["stale"] == 1     # replay of an older sample
    assert _feed_all(sec, s2)                                         # the genuine next one still passes
    assert _feed_all(sec, s2) == [] and sec.failures["stale"] == 2     # replay at the same freshness


def test_freshness_window_and_reconstruction():
    packer = _signed_packer()
    sec = secoc.SecureInput(KEY, ("VEH_AUTH",))
    assert _feed_all(sec, _sample(packer, 10))
    window = secoc.freshness_window()
    assert _feed_all(sec, _sample(packer, 10 + window + 1)) == [] and sec.failures["stale"] == 1
    assert _feed_all(sec, _sample(packer, 10 + window))                   # at the edge: accepted, a gap counted
    assert sec.gaps["VEH_AUTH"] == window - 1
    n = secoc.FRESHNESS_MASK + 20                                           # beyond the carried bits
    sec2 = secoc.SecureInput(KEY, ("VEH_AUTH",))
    assert _feed_all(sec2, _sample(packer, n - 10)) == []                  # > 20 bits: the first sample cannot be placed
    sec2._last["VEH_AUTH"] = n - 10
    assert _feed_all(sec2, _sample(packer, n))
    assert sec2.stats()["last_freshness"]["VEH_AUTH"] == n


def test_preempting_forger_does_not_lock_out_the_genuine_stream():
    """Forged frames with the next counter come first; the genuine sample replaces them and verifies,
    and the E2E receiver behind the filter never saw the forged counters."""
    packer, plain = _signed_packer(), Packer(signer=None)
    sec = secoc.SecureInput(KEY, ("VEH_AUTH",))
    rx = Receiver(accept=messages.STATE_MESSAGES)
    for n in range(1, 20):
        _feed_all(sec, messages.state_frames(plain, _state(10 * n, x=-30.0), 1e-3, n % 16))   # forged, counter n
        for f in _feed_all(sec, _sample(packer, n)):
            assert rx.feed(f) is not None
    assert sec.verified["VEH_AUTH"] == 19 and sec.failures["unauthenticated"] == 6 * 19
    assert rx.rejected_total == 0


def test_command_pair_signed_with_the_ecu_cycle():
    packer = _signed_packer()
    frames = messages.command_frames(packer, messages.Command(70000, 0.01, (100.0, 0.0, 0.0, 0.0)))
    assert len(frames) == 3
    assert C.decode_raw(frames[2].arbitration_id, frames[2].data)["freshness"] == 70000 & secoc.FRESHNESS_MASK
    sec = secoc.SecureInput(KEY, ("ECU_CMD_AUTH",))
    sec._last["ECU_CMD_AUTH"] = 69990
    assert len(_feed_all(sec, frames)) == 2


def test_profile_off_is_the_default():
    secoc.configure(None)
    assert Packer().signer is None and secoc.process_input(("VEH_AUTH",)) is None
    assert len(messages.command_frames(Packer(), messages.Command(1, 0.0, (0.0,) * 4))) == 2


def test_keygen_and_load(tmp_path, monkeypatch):
    path = secoc.keygen(tmp_path / "k" / "key")
    assert os.stat(path).st_mode & 0o777 == 0o600 and len(secoc.load_key(path)) == 16
    with pytest.raises(secoc.KeyFileError, match="exists"):
        secoc.keygen(path)
    with pytest.raises(secoc.KeyFileError, match="inside the repository"):
        secoc.keygen(secoc.REPO_ROOT / "key.hex")
    (tmp_path / "bad").write_text("zz")
    with pytest.raises(secoc.KeyFileError, match="hil keygen"):
        secoc.load_key(tmp_path / "bad")
    monkeypatch.setenv(secoc.KEY_ENV, str(path))
    assert secoc.key_from(None) == secoc.load_key(path)
    monkeypatch.delenv(secoc.KEY_ENV)
    assert secoc.key_from(None) is None


def test_a_bad_crc_frame_is_not_held_and_does_not_void_the_genuine_sample():
    packer = _signed_packer()
    sec = secoc.SecureInput(KEY, ("VEH_AUTH",))
    frames = _sample(packer, 1)
    bad = bytearray(frames[2].data)
    bad[7] ^= 0xFF
    garbage = can.Message(arbitration_id=frames[2].arbitration_id, data=bytes(bad), is_extended_id=False)
    out = _feed_all(sec, frames[:-1]) + sec.feed(garbage)
    assert out == [garbage]                                  # passed on: the E2E receiver counts it as crc
    assert len(sec.feed(frames[-1])) == 6 and sec.failures_total == 0


def test_forged_frames_interleaved_with_the_genuine_sample_do_not_void_it():
    packer, plain = _signed_packer(), Packer(signer=None)
    sec = secoc.SecureInput(KEY, ("VEH_AUTH",))
    genuine = _sample(packer, 3)
    forged = messages.state_frames(plain, _state(30, x=-30.0), 1e-3, 3)       # same counter, E2E valid
    mixed = [genuine[0], forged[0], genuine[1], genuine[2], forged[2], forged[1], genuine[3], genuine[4], genuine[5]]
    assert _feed_all(sec, mixed) == []
    out = sec.feed(genuine[6])
    assert [bytes(f.data) for f in out] == [bytes(f.data) for f in genuine[:6]]
    assert sec.failures["mac"] == 0 and sec.failures["unauthenticated"] == 3


def test_every_frame_of_the_sample_followed_by_a_forged_one_still_verifies():
    packer, plain = _signed_packer(), Packer(signer=None)
    sec = secoc.SecureInput(KEY, ("VEH_AUTH",))
    genuine = _sample(packer, 4)
    forged = messages.state_frames(plain, _state(40, x=-30.0), 1e-3, 4)
    mixed = [f for pair in zip(genuine[:6], forged) for f in pair]       # the forged frame is always the newest
    assert _feed_all(sec, mixed) == [] and len(sec.feed(genuine[6])) == 6 and sec.failures["mac"] == 0


class _ListBus:
    """Unit-test stand-in for a bus: hands out the given frames (None between them), then nothing."""

    def __init__(self, frames):
        self.frames = list(frames)

    def recv(self, timeout):
        return self.frames.pop(0) if self.frames else None


def test_receive_loop_passes_every_frame_without_the_profile_and_only_verified_samples_with_it():
    genuine = _sample(_signed_packer(), 1)                          # six VEH frames and VEH_AUTH
    forged = _sample(_signed_packer(bytes(16)), 2)                  # another key
    got, t = [], iter(range(100))
    bus = _ListBus([None] + genuine + forged)
    secoc.receive_loop(bus, None, lambda f, now: got.append((f.arbitration_id, now)), lambda: not bus.frames,
                       clock=lambda: next(t))
    assert [g[0] for g in got] == [f.arbitration_id for f in genuine + forged] and got[0][1] == 0   # each with its time
    got.clear()
    bus = _ListBus(genuine + forged)
    sec = secoc.SecureInput(KEY, (messages.STATE_AUTH,))
    secoc.receive_loop(bus, sec, lambda f, now: got.append(f.arbitration_id), lambda: not bus.frames)
    assert got == [f.arbitration_id for f in genuine[:-1]]          # the verified sample's frames only
