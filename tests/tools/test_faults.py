"""The fault gateway's rules (tools.faults) on frames handed to it directly; the gateway between
real processes is tested in tests/integration/test_faults_processes.py."""

import can
import pytest

from dbc import messages
from dbc.codec import Packer, Receiver
from dbc.contract import VehicleState
from tools.faults import FaultGateway, FaultSpecError, parse_spec


class Sink:
    """Stands in for a bus: collects what the gateway sends."""
    def __init__(self):
        self.frames = []

    def send(self, frame):
        self.frames.append(frame)


def _state(step):
    return VehicleState(plant_step=step, sim_time_s=step * 1e-3, vx_mps=25.0, vy_mps=0.1, yaw_rate_radps=0.01,
                        yaw_rad=0.0, x_m=step * 0.025, y_m=0.0, road_wheel_angle_rad=0.0, ax_mps2=0.0, ay_mps2=0.0,
                        drive_torque_nm=0.0, brake_torque_nm=(0.0,) * 4, wheel_speed_radps=(80.0,) * 4)


def _gateway(spec, seed=1):
    rules, _ = parse_spec(spec)
    ecu, plant = Sink(), Sink()
    gw = FaultGateway(ecu, plant, rules, seed)
    gw.t0 = 0.0
    return gw, ecu, plant


def _veh_frames(n, packer=None):
    packer = packer or Packer()
    return [(k * 0.010, f) for k in range(n) for f in messages.state_frames(packer, _state(10 * k), 1e-3, k % 16)]


def _run(gw, frames):
    """Feed plant-side frames at their times; returns what went to the ECU side (due times resolved)."""
    out = []
    for t, frame in frames:
        for due, f in gw._apply(gw.to_ecu, frame, t):
            out.append((t if due is None else due, f))
    return out


def test_spec_strings_and_toml_parse_and_bad_items_say_what_to_write(tmp_path):
    rules, seed = parse_spec("drop=VEH_*:0.10,delay=ECU_*:5ms±2ms,dup=VEH_POSE:0.01,burst=VEH_*:10@1s,"
                             "silent=SCN_*:2s+0.3s,flip=*:1e-4,reorder=VEH_DYN:0.5,delay=VEH_TIME:1ms~0.5ms,seed=7")
    assert seed == 7 and [r.kind for r in rules] == ["drop", "delay", "dup", "burst", "silent", "flip", "reorder", "delay"]
    assert rules[1].delay_s == pytest.approx(0.005) and rules[1].jitter_s == pytest.approx(0.002) and rules[1].jitter == "uniform"
    assert rules[3].count == 10 and rules[3].every_s == 1.0
    assert rules[4].start_s == 2.0 and rules[4].length_s == pytest.approx(0.3)
    assert rules[7].jitter == "normal"
    toml = tmp_path / "f.toml"
    toml.write_text('seed = 3\n[drop]\n"VEH_*" = 0.1\n[delay]\n"ECU_*" = "5ms+-2ms"\n')
    rules, seed = parse_spec(str(toml))
    assert seed == 3 and [(r.kind, r.glob) for r in rules] == [("drop", "VEH_*"), ("delay", "ECU_*")]
    assert parse_spec("") == ([], None) and parse_spec(None) == ([], None)
    for bad, hint in (("drop=VEH_*:1.5", "outside"), ("lose=VEH_*:0.1", "unknown fault kind"), ("drop=VEH_*", "KIND=GLOB:ARG"),
                      ("delay=*:5 parsecs", "bad time"), ("burst=*:x@1s", "N@PERIOD"), ("silent=*:2s", "START"),
                      (str(tmp_path / "missing.toml"), "cannot read")):
        with pytest.raises(FaultSpecError, match=hint) as err:
            parse_spec(bad)
        assert "\n" not in str(err.value)


def test_drop_rate_is_seeded_repeatable_and_counted_per_message():
    frames = _veh_frames(500)
    a, _, _ = _gateway("drop=VEH_*:0.10", seed=5)
    b, _, _ = _gateway("drop=VEH_*:0.10", seed=5)
    c, _, _ = _gateway("drop=VEH_*:0.10", seed=6)
    out_a, out_b, out_c = _run(a, frames), _run(b, frames), _run(c, frames)
    assert [f.data for _, f in out_a] == [f.data for _, f in out_b]          # same seed, same faults
    assert [f.data for _, f in out_a] != [f.data for _, f in out_c]
    dropped = sum(a.counts["drop"].values())
    assert dropped == len(frames) - len(out_a)
    assert 0.08 * len(frames) < dropped < 0.12 * len(frames)                 # 3000 frames: 10 % +- 2 sigma-ish
    assert set(a.counts["drop"]) == set(messages.STATE_MESSAGES)
    assert a.stats()["faults_total"]["drop"] == dropped


def test_bursts_drop_n_frames_of_each_message_each_period_and_silence_drops_a_window():
    gw, _, _ = _gateway("burst=VEH_*:10@1s")
    out = _run(gw, _veh_frames(250))                   # 2.5 s: bursts at 1 s and 2 s
    assert gw.counts["burst"] == {name: 20 for name in messages.STATE_MESSAGES}
    times = sorted({round(t, 3) for t, f in out})
    assert 1.0 not in times and 1.09 not in times and 1.1 in times and 2.1 in times and 0.99 in times
    gw, _, _ = _gateway("silent=VEH_POSE:1s+0.3s")
    out = _run(gw, _veh_frames(200))
    pose_id = Packer().contract.spec("VEH_POSE").frame_id
    pose_t = [t for t, f in out if f.arbitration_id == pose_id]
    assert not any(1.0 <= t < 1.3 for t in pose_t) and gw.counts["silent"]["VEH_POSE"] == 30
    assert len(out) == 6 * 200 - 30


def test_delay_dup_reorder_and_bit_flips_do_what_they_say():
    gw, _, _ = _gateway("delay=*:5ms±2ms")
    frames = _veh_frames(100)
    out = _run(gw, frames)
    lags = [due - t for (due, _), (t, _) in zip(out, frames)]
    assert all(0.003 - 1e-9 <= lag <= 0.007 + 1e-9 for lag in lags) and max(lags) - min(lags) > 0.003
    gw, _, _ = _gateway("dup=VEH_POSE:1.0")
    out = _run(gw, _veh_frames(10))
    assert len(out) == 70 and gw.counts["dup"]["VEH_POSE"] == 10
    rx = Receiver()
    assert sum(rx.feed(f, now=t) is None for t, f in out) == 10 and rx.duplicates == 10   # copies: duplicates, not faults
    assert rx.rejected_total == 0
    gw, _, _ = _gateway("reorder=VEH_TIME:1.0")
    out = _run(gw, _veh_frames(3))
    names = [Packer().contract.by_id[f.arbitration_id].name for _, f in out]
    assert names[:2] == ["VEH_DYN", "VEH_TIME"] and len(out) == 18             # held back behind the next frame
    gw, _, _ = _gateway("flip=*:0.02")
    frames = _veh_frames(100)
    out = _run(gw, frames)
    changed = sum(a.data != b.data for (_, a), (_, b) in zip(frames, out))
    assert changed == sum(gw.counts["flip"].values()) and 0.6 * 600 < changed < 0.9 * 600   # 1 - 0.98^64 = 73 %
    rx = Receiver()
    accepted = [rx.feed(f, now=t) for t, f in out]
    assert rx.rejected["crc"] > 0.95 * changed - 5 and sum(a is not None for a in accepted) >= 600 - changed


def test_both_directions_have_their_own_stream_and_unknown_ids_pass():
    gw, ecu, plant = _gateway("drop=ECU_*:1.0")
    cmd = messages.command_frames(Packer(), messages.Command(1, 0.0, (0.0,) * 4))
    assert gw._apply(gw.to_plant, cmd[0], 0.0) == []
    other = can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False)
    assert len(gw._apply(gw.to_plant, other, 0.0)) == 1
    gw._on_frame(gw.to_plant, other)
    assert plant.frames and not ecu.frames and gw.forwarded["ecu->plant"] == 1
