"""The analyser end to end on synthetic traces written with the project's own frame builders."""

import argparse
import json
import math

import can
import numpy as np
import pytest
import synth_trace as synth_mod

from dbc.reference import lane_change_reference
from tools import kpi
from tools.analyze import analyze, main

REQUIRED = ("dtc_m", "collision", "overshoot_pct", "settling_s", "rise_s", "y_rms_m", "y_nrmse_pct", "psi_rms_rad",
            "r_rms_radps", "d_off_m", "ay_max_mps2", "beta_max_deg", "deadline_misses", "fallback_cycles",
            "period_ms_mean", "period_ms_p99_dev", "period_ms_max_gap", "latency_ms_p99", "input_age_ms_p99",
            "solve_ms_p50", "solve_ms_p99", "solve_ms_max", "cycles", "bad_frames", "bad_frame_kinds", "scenario",
            "messages")
GARBLED_LINES = ("this is not a frame", "(1700000001.000000) vcan0 12", "(1700000001.500000) vcan0 121#11223",
                 "(1700000002.0) vcan0 XYZ#0011")


def with_faults(messages):
    """The synthetic frames plus one unknown id and one VEH_DYN frame with a bad CRC."""
    msgs = list(messages)
    i_dyn = next(i for i, m in enumerate(msgs) if m.arbitration_id == 0x121 and m.timestamp > 2.0)
    msgs[i_dyn] = synth_mod.corrupt_crc(msgs[i_dyn])
    msgs.insert(100, synth_mod.unknown_frame(msgs[100].timestamp))
    return msgs


def faulty_log(tmp_path, synth):
    path = synth_mod.write_log(tmp_path / "run.log", with_faults(synth.messages))
    lines = path.read_text().splitlines()
    for k, bad in zip((10, 500, 1000, 3000), GARBLED_LINES[:3] + ("",)):
        if bad:
            lines.insert(k, bad)
    lines.append(GARBLED_LINES[3])
    lines.append("(1700000006.100000) vcan0 1")          # cut off by Ctrl-C
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def clean(tmp_path_factory, synth):
    path = synth_mod.write_log(tmp_path_factory.mktemp("clean") / "candump.log", synth.messages, candump_style=True)
    return path, analyze(path)


def expected_step(synth):
    info, v = synth.info, synth_mod.SPEED
    k0 = int(np.argmax(synth.x >= info.trigger_x_m - 1e-9))
    y0, yf = synth.y[k0], synth.y[-1]
    amp = yf - y0

    def x_at(level):
        return info.ref_inflection_x_m + synth_mod.LAG_M - math.log(info.ref_amplitude_m / level - 1) / info.ref_slope_per_m

    rise = (x_at(y0 + 0.9 * amp) - x_at(y0 + 0.1 * amp)) / v
    settle = x_at(yf - 0.02 * amp) / v - synth.t_state[k0]
    return k0, rise, settle


def test_required_keys_and_known_control_kpis(clean, synth):
    _, r = clean
    for key in REQUIRED:
        assert key in r, key
    k0, rise, settle = expected_step(synth)
    assert r["rise_s"] == pytest.approx(rise, abs=2e-3)
    assert r["settling_s"] == pytest.approx(settle, abs=2e-3)
    assert r["overshoot_pct"] < 0.05                       # a logistic does not overshoot (quantisation only)
    info = synth.info
    dtc = kpi.distance_to_collision(synth.x, synth.y, synth.yaw, info.lead_rear_x_m, info.lead_center_y_m,
                                    info.lead_length_m, info.lead_width_m)
    assert not r["collision"]
    assert r["dtc_m"] == pytest.approx(dtc["dtc_m"], abs=3e-3)
    assert 0.3 < r["dtc_m"] < 0.7
    y_ref, _, _ = lane_change_reference(synth.x, synth_mod.SPEED, info.ref_amplitude_m, info.ref_slope_per_m,
                                        info.ref_inflection_x_m)
    assert r["y_rms_m"] == pytest.approx(kpi.rms((synth.y - y_ref)[k0:]), abs=1e-3)
    assert r["y_nrmse_pct"] == pytest.approx(r["y_rms_m"] / np.max(np.abs(y_ref[k0:])) * 100, rel=1e-6)
    assert abs(r["d_off_m"]) < 2e-3
    assert r["ay_max_mps2"] == pytest.approx(np.max(np.abs(synth_mod.SPEED * np.gradient(synth.yaw, synth.t_state))),
                                             rel=0.02)
    assert r["scenario"]["set_id"] == 1 and r["scenario"]["speed_set_mps"] == pytest.approx(25.0)
    assert r["control"]["constraints"]["violations"] == 0
    assert r["control"]["ecu_ref_y_dev_max_m"] < 0.2       # ECU_REF follows the rebuilt reference


def test_known_timing_kpis(clean, synth):
    _, r = clean
    assert r["bad_frames"] == 0
    assert r["cycles"] == len(synth.cmd)
    assert r["deadline_misses"] == 3 and r["fallback_cycles"] == 2
    assert r["timing"]["mode_counts"] == {"INIT": 3, "ACTIVE": len(synth.cmd) - 5, "FALLBACK": 2}
    assert r["period_ms_max_gap"] == pytest.approx(70.0, abs=1e-3)      # the skipped cycle
    assert r["period_ms_p99_dev"] == pytest.approx(0.4, abs=1e-3)       # every 7th command 0.4 ms late
    assert r["timing"]["skipped_cycles"] == 1
    assert r["solve_ms_max"] == pytest.approx(1.09, abs=1e-6) and r["solve_ms_p50"] == pytest.approx(1.04, abs=1e-6)
    assert r["input_age_ms_p99"] == pytest.approx(4.4, abs=1e-6)
    assert r["cycle_latency_ms_p99"] == pytest.approx(1.2, abs=1e-6)
    # state -> command latency: steer frame (brake frame + 0.1 ms) minus the last complete state burst before it
    cmd_t = np.array([t + 0.0001 for _, t in synth.cmd])
    done = synth.state_done_t
    lat = (cmd_t - done[np.searchsorted(done, cmd_t, side="right") - 1]) * 1000
    assert r["latency_ms_p99"] == pytest.approx(np.percentile(lat, 99), abs=1e-3)
    m = r["messages"]["VEH_POSE"]
    assert m["count"] == len(synth.t_state) and m["period_ms_mean"] == pytest.approx(10.0, abs=1e-6)
    assert m["jitter_ms_p99"] < 1e-3
    assert m["expected_ms"] == 10
    assert 5.0 < r["bus_load_pct"] < 40.0


def test_bad_lines_unknown_id_and_bad_crc_are_counted(tmp_path, synth, clean):
    r = analyze(faulty_log(tmp_path, synth))
    kinds = r["bad_frame_kinds"]
    assert kinds["garbled_line"] == 5
    assert kinds["unknown_id"] == 1
    assert kinds["crc"] == 1
    assert r["bad_frames"] == 7
    _, ref = clean
    for key in ("dtc_m", "overshoot_pct", "settling_s", "rise_s", "y_rms_m", "deadline_misses", "cycles",
                "solve_ms_p99", "period_ms_max_gap"):
        assert r[key] == pytest.approx(ref[key], abs=1e-3), key


def test_candump_and_hil_record_logs_agree(tmp_path, synth, clean):
    rec = synth_mod.write_log(tmp_path / "record.log", synth.messages)     # python-can Logger, " R" suffix
    a = analyze(rec)
    _, b = clean
    a.pop("trace")
    _, b = clean
    b = dict(b)
    b.pop("trace")
    assert a == b


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log.gz"])
def test_other_formats_give_the_same_kpis(tmp_path, synth, suffix):
    msgs = with_faults(synth.messages)
    ref = analyze(synth_mod.write_log(tmp_path / "run.log", msgs))
    path = tmp_path / f"run{suffix}"
    with can.Logger(str(path)) as logger:
        for m in msgs:
            logger.on_message_received(can.Message(timestamp=m.timestamp + synth_mod.T_ABS0, arbitration_id=m.arbitration_id,
                                                   data=m.data, is_extended_id=False, channel=0))
    r = analyze(path)
    assert r["bad_frame_kinds"] == ref["bad_frame_kinds"]
    for key in ("dtc_m", "overshoot_pct", "settling_s", "rise_s", "y_rms_m", "psi_rms_rad", "r_rms_radps", "d_off_m",
                "ay_max_mps2", "beta_max_deg", "deadline_misses", "fallback_cycles", "cycles", "solve_ms_p99"):
        assert r[key] == pytest.approx(ref[key], abs=1e-9), key
    for key in ("period_ms_mean", "period_ms_p99_dev", "period_ms_max_gap", "latency_ms_p99"):
        assert r[key] == pytest.approx(ref[key], abs=2e-3), key       # timestamp resolution of the format


def test_mid_stream_trace_without_scenario_frames(tmp_path):
    s = synth_mod.build(duration_s=3.0, with_scenario=False, start_s=1.23)
    r = analyze(synth_mod.write_log(tmp_path / "mid.log", s.messages, candump_style=True))
    assert r["scenario"] is None
    assert r["dtc_m"] is None and r["overshoot_pct"] is None and r["collision"] is None
    assert any("SCN" in n for n in r["notes"])
    assert r["cycles"] > 40 and r["period_ms_mean"] == pytest.approx(35.0, abs=0.5)
    assert r["ay_max_mps2"] > 0 and r["beta_max_deg"] is not None
    assert r["bad_frames"] == 0


def test_warmup_window_discards_the_early_gap(tmp_path, clean):
    path, _ = clean
    r = analyze(path, warmup_s=4.0)
    assert r["period_ms_max_gap"] < 36.0
    assert r["deadline_misses"] == 3                       # counters are over the whole trace


def _args(trace, **kw):
    d = dict(trace=str(trace), dbc=None, truth=None, json=False, plots=None)
    d.update(kw)
    return argparse.Namespace(**d)


def test_main_missing_files_exit_2(tmp_path, capsys, clean):
    path, _ = clean
    for args in (_args(tmp_path / "nope.log"), _args(path, truth=str(tmp_path / "nope.csv")),
                 _args(path, dbc=str(tmp_path / "nope.dbc")), _args(tmp_path)):
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("hil analyze:") and "\n" not in err


def test_a_trace_with_no_decodable_frame_exits_1_with_one_line(tmp_path, capsys, clean):
    trace = tmp_path / "foreign.log"
    trace.write_text("(1.000000) vcan0 7FF#0011\n(1.010000) vcan0 123#zz\n(1.020000) vcan0 101#0000000000000000\n")
    assert main(_args(trace)) == 1
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith("hil analyze:") and "\n" not in err and "no frame" in err
    assert captured.out == ""


def test_main_json_plots_and_truth(tmp_path, capsys, synth, clean):
    path, _ = clean
    truth = tmp_path / "truth.csv"
    t = synth.t_state
    cols = {"time_s": t, "ax_mps2": np.zeros_like(t), "ay_mps2": 5.0 * np.sin(t)}
    for w in ("fl", "fr", "rl", "rr"):
        cols[f"fx_{w}_n"] = -200.0 * np.ones_like(t)
        cols[f"fy_{w}_n"] = 3000.0 * np.sin(t)
        cols[f"fz_{w}_n"] = 4000.0 * np.ones_like(t)
    with open(truth, "w") as f:
        f.write(",".join(cols) + ",comment\n")
        for k in range(t.size):
            f.write(",".join(f"{cols[c][k]:.6f}" for c in cols) + ",x\n")
    plots = tmp_path / "plots"
    assert main(_args(path, json=True, plots=str(plots), truth=str(truth))) == 0
    r = json.loads(capsys.readouterr().out)
    for key in REQUIRED:
        assert key in r
    expected_kamm = math.hypot(200.0, 3000.0 * max(np.abs(np.sin(t)))) / (0.9 * 4000.0)
    assert r["kamm_max"]["fl"] == pytest.approx(expected_kamm, rel=1e-6)
    assert r["friction"]["gg_source"] == "truth"
    for png in ("tracking.png", "path.png", "actuators.png", "gg.png", "kamm.png", "solve_time.png",
                "command_period.png"):
        assert (plots / png).is_file(), png
    # without truth: no Kamm KPIs, and a note says why (the plot is skipped with the same note)
    assert main(_args(path)) == 0
    out = capsys.readouterr().out
    assert "no Kamm-circle KPIs" in out and "DTC" in out


def test_hil_cli_analyze(clean, capsys):
    from tools.cli import main as hil
    path, _ = clean
    assert hil(["analyze", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cycles"] > 0


def test_a_trace_read_in_small_chunks_gives_the_same_analysis(tmp_path, synth, monkeypatch):
    """The reader streams candump text CHUNK_LINES at a time (an hour's trace in flat memory): with
    chunks of 7 lines, garbled lines among them, every figure is the one of a single-chunk read."""
    from tools.analysis import reading
    path = faulty_log(tmp_path, synth)
    whole = analyze(path)
    monkeypatch.setattr(reading, "CHUNK_LINES", 7)
    chunked = analyze(path)
    assert chunked == whole and chunked["bad_frame_kinds"]["garbled_line"] == 5
    assert chunked["frames"] == len(reading.read_trace(path)[0]) > 1000
