"""`hil analyze` on attacked traces (issue #12 item 4, keyless part): integrity ok / suspect / failed,
no silent "no collision", and timing from the frames that passed the checks only."""

import can
import pytest
import synth_trace as synth_mod

from dbc.codec import Packer, load_contract
from dbc.messages import Command, command_frames
from tools.analysis.text import format_summary
from tools.analyze import analyze

C = load_contract()
VEH = {C.spec(n).frame_id for n in ("VEH_TIME", "VEH_DYN", "VEH_POSE", "VEH_STEER_ACC", "VEH_BRAKE", "VEH_WHEEL")}


def _log(tmp_path, name, messages):
    return synth_mod.write_log(tmp_path / f"{name}.log", sorted(messages, key=lambda m: m.timestamp))


def _forged_state(msg: can.Message, after_s: float = 0.003) -> can.Message:
    """The same VEH frame with x - 30 m (VEH_POSE) or vx - 5 m/s (the rest), counter + 1, a valid CRC,
    `after_s` after the genuine frame."""
    spec = C.by_id[msg.arbitration_id]
    values = C.decode_raw(msg.arbitration_id, bytes(msg.data))
    counter = (int(values.pop("alive_counter")) + 1) % 16
    values.pop("crc8")
    if spec.name == "VEH_POSE":
        values["x"] = max(values["x"] - 30.0, 0.0)
    out = Packer(C).pack(spec.name, values, counter=counter, saturate=True)
    out.timestamp = msg.timestamp + after_s
    return out


def test_a_clean_trace_is_ok_and_trusted(tmp_path, synth):
    r = analyze(_log(tmp_path, "clean", synth.messages))
    assert r["integrity"] == "ok" and r["kpis_trusted"] is True
    assert r["integrity_evidence"]["conflicts"] == 0 and r["integrity_evidence"]["implausible_jumps"] == 0
    assert "INTEGRITY" not in format_summary(r)


def test_a_bad_crc_flood_does_not_pollute_the_command_timing(tmp_path, synth):
    clean = analyze(_log(tmp_path, "clean", synth.messages))
    steer = [m for m in synth.messages if m.arbitration_id == C.spec("ECU_STEER_CMD").frame_id]
    flood = []
    t = 0.0
    while t < synth.messages[-1].timestamp:          # 100 Hz of steer frames with a bad CRC
        bad = synth_mod.corrupt_crc(steer[int(t / 0.035) % len(steer)])
        bad.timestamp = t
        flood.append(bad)
        t += 0.010
    r = analyze(_log(tmp_path, "flood", synth.messages + flood))
    assert r["bad_frame_kinds"]["crc"] == len(flood) > 500
    assert r["period_ms_p99_dev"] == pytest.approx(clean["period_ms_p99_dev"], abs=1e-9)     # was 34 ms, issue #12
    assert r["messages"]["ECU_STEER_CMD"]["jitter_ms_p99"] == pytest.approx(clean["messages"]["ECU_STEER_CMD"]["jitter_ms_p99"])
    assert r["messages"]["ECU_STEER_CMD"]["wire_count"] == r["messages"]["ECU_STEER_CMD"]["count"] + len(flood)
    assert r["integrity"] == "ok"                    # bad CRCs are refused faults, not a second consistent sender


def test_forged_state_pre_empting_right_after_the_genuine_frame_is_refused_as_early_and_contained(tmp_path, synth):
    forged = [_forged_state(m) for m in synth.messages if m.arbitration_id in VEH and 2.0 <= m.timestamp < 4.0]
    r = analyze(_log(tmp_path, "forged", synth.messages + forged))
    ev = r["integrity_evidence"]
    assert ev["early_frames"] > 0.95 * len(forged) and ev["conflicts"] < 0.05 * len(forged)     # the rhythm rule
    assert ev["implausible_jumps"] == 0 and "VEH_POSE" in ev["intruded_messages"]
    assert r["integrity"] == "suspect" and r["integrity_contained"] is True and r["kpis_trusted"] is False
    assert r["notes"][0].startswith("integrity suspect") and "contained" in r["notes"][0]
    assert "cannot be trusted" in r["notes"][0]
    text = format_summary(r)
    assert text.startswith("INTEGRITY SUSPECT") and "NOT TRUSTED" in text                # no silent "no collision"


def test_forged_state_pre_empting_just_before_the_genuine_slot_cannot_be_told_apart_and_fails(tmp_path, synth):
    # 9 ms after the genuine frame, 1 ms before the next one's slot: within the rhythm's tolerance
    forged = [_forged_state(m, 0.009) for m in synth.messages if m.arbitration_id in VEH and 2.0 <= m.timestamp < 4.0]
    r = analyze(_log(tmp_path, "forged", synth.messages + forged))
    ev = r["integrity_evidence"]
    assert ev["conflicts"] > 100 and ev["implausible_jumps"] > 0 and "VEH_POSE" in ev["conflicting_messages"]
    assert r["integrity"] == "failed" and r["integrity_contained"] is False and r["kpis_trusted"] is False
    assert ev["conflict_longest_s"] > 1.5
    assert ev["state_lost_under_attack_s"] > 1.5          # every genuine frame lost, every forged sample refused
    assert r["notes"][0].startswith("integrity failed") and "not contained" in r["notes"][0]
    assert format_summary(r).startswith("INTEGRITY FAILED")


def test_a_short_forged_burst_is_suspect_and_a_stream_running_ahead_is_counter_divergence(tmp_path, synth):
    packer = Packer(C)
    ahead = []
    for k, t in synth.cmd[60:66]:                    # 6 forged commands, counter 6 ahead of the ECU's
        for f in command_frames(packer, Command(k + 6, 0.2, (4000.0, 0.0, 0.0, 0.0))):
            f.timestamp = t + 0.005
            ahead.append(f)
    r = analyze(_log(tmp_path, "ahead", synth.messages + ahead))
    assert r["integrity"] == "suspect" and r["kpis_trusted"] is False
    assert r["integrity_evidence"]["counter_divergence"] >= 8 and r["bad_frame_kinds"]["conflict"] >= 8
    assert r["cycles"] > 0 and r["messages"]["ECU_STEER_CMD"]["count"] == len(synth.cmd)   # the genuine ones kept


def test_a_lockstep_trace_is_not_judged_by_the_rhythm_and_a_real_time_one_is():
    from dbc.contract import VehicleState
    from dbc.messages import state_frames
    from tools.analysis.decoding import decode

    def trace(step_per_sample, gap_s):
        packer, out = Packer(C), []
        for k in range(40):
            st = VehicleState(plant_step=k * step_per_sample, sim_time_s=k * step_per_sample * 1e-3, vx_mps=25.0, vy_mps=0.0,
                              yaw_rate_radps=0.0, yaw_rad=0.0, x_m=25.0 * k * step_per_sample * 1e-3, y_m=0.0,
                              road_wheel_angle_rad=0.0, brake_torque_nm=(0.0,) * 4, wheel_speed_radps=(80.0,) * 4,
                              ax_mps2=0.0, ay_mps2=0.0, drive_torque_nm=0.0)
            for f in state_frames(packer, st, 1e-3, k % 16):
                f.timestamp = 100.0 + min(k, 10) * 0.010 + max(k - 10, 0) * gap_s   # on time, then faster
                out.append(f)
        return decode(iter(out), C)

    lockstep = trace(35, 0.002)                     # one sample per ECU cycle, then 2 ms apart on the wall clock
    assert lockstep.receiver["rejected"]["early"] == 0 and len(lockstep.states) == 40
    realtime = trace(10, 0.002)                     # the same pace in real time: 5 times too fast, early ...
    from dbc.integrity import RHYTHM_REANCHOR_FRAMES
    assert realtime.receiver["rejected"]["early"] == 6 * (RHYTHM_REANCHOR_FRAMES - 1)     # ... until followed anew
