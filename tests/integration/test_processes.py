"""ECU and plant as separate processes on the loopback bus, in lockstep (deterministic)."""

import json
from pathlib import Path

import can
import pytest

from dbc import messages
from dbc.codec import Receiver
from plant.scenario import load_scenario
from tools.campaign import campaign
from tools.session import run_session

pytestmark = pytest.mark.slow


def _short_scenario(tmp_path: Path, name: str, **changes) -> str:
    text = Path(load_scenario("nominal").path).read_text()
    lines = []
    for line in text.splitlines():
        key = line.split("=")[0].strip()
        if key in changes:
            line = f"{key} = {changes[key]}"
        lines.append(line)
    path = tmp_path / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _commands(trace):
    rx, asm, out = Receiver(), messages.command_assembler(), []
    for frame in can.LogReader(str(trace)):
        accepted = rx.feed(frame, now=frame.timestamp)
        if accepted:
            cmd = asm.feed(*accepted)
            if cmd is not None:
                out.append(cmd)
    return out, rx


def test_plant_refuses_a_scenario_the_bus_cannot_carry(tmp_path):
    import subprocess
    import sys
    scenario = _short_scenario(tmp_path, "too_long", duration_s=90.0)
    r = subprocess.run([sys.executable, "-m", "plant.cli", "run", "--bus", "virtual", "--scenario", scenario, "--lockstep"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    # 90 s at 90 km/h is 2250 m: past VEH_POSE.x (the duration itself fits SCN_BRAKE.duration, 11.6 h)
    assert "position range" in r.stderr and "make it a track" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_lockstep_runs_are_deterministic_and_change_lane(tmp_path):
    scenario = _short_scenario(tmp_path, "short", duration_s=3.5)
    a = run_session("loopback", scenario, "planar", tmp_path / "a", lockstep=True)
    b = run_session("loopback", scenario, "planar", tmp_path / "b", lockstep=True)
    assert a["plant"]["error"] is None and a["plant"]["sim_time_s"] == pytest.approx(3.5)
    cmd_a, rx_a = _commands(a["trace"])
    cmd_b, _ = _commands(b["trace"])
    assert rx_a.rejected_total == 0
    # 100 cycles of 35 ms, plus the ECU's answer to the final sample after which the plant stops
    assert len(cmd_a) == 101 and cmd_a == cmd_b          # same commands, bit for bit
    assert max(c.road_wheel_angle_cmd_rad for c in cmd_a) > 0.02   # it does steer left into the manoeuvre
    assert a["ecu"]["deadline_misses"] == 0 and a["ecu"]["solver_failures"] == 0
    assert a["plant"]["gate"]["rejected_total"] == 0 and a["plant"]["gate"]["accepted"] == 100


def test_campaign_of_two_short_runs_end_to_end_and_resumable(tmp_path):
    scenarios = [_short_scenario(tmp_path, "fast_a", duration_s=6.0),
                 _short_scenario(tmp_path, "fast_b", duration_s=6.0, mu=0.6)]
    out = tmp_path / "campaign"
    summary = campaign(controllers=("planar",), out_dir=out, scenarios=scenarios)
    assert summary["runs"] == 2 and summary["failed"] == 0 and summary["ran_now"] == 2
    results = json.loads((out / "results.json").read_text())["runs"]
    assert {r["scenario"] for r in results} == {"fast_a", "fast_b"}
    for r in results:
        assert r["ok"] and r["collision"] is False and r["dtc_m"] > 0.0
        assert r["scenario_info"]["mu_nominal"] in (0.9, 0.6)
    assert (out / "report.md").read_text().count("fast_") >= 2
    again = campaign(controllers=("planar",), out_dir=out, scenarios=scenarios)
    assert again["ran_now"] == 0 and again["runs"] == 2          # finished runs are skipped


def test_ecu_memory_does_not_grow_over_a_long_run(tmp_path):
    # 40 s of driving (the longest the SCN_LEAD duration signal carries) = 1140 ECU cycles, in
    # lockstep so it takes seconds; the ECU loop is the same as in real time, gc frozen after
    # start-up and only young collections in the slack
    scenario = _short_scenario(tmp_path, "long", duration_s=40.0)
    run = run_session("loopback", scenario, "planar", tmp_path / "run", lockstep=True, record=False, truth=False)
    ecu = run["ecu"]
    assert ecu["cycles"] >= 1140
    rss = ecu["rss_mb"]
    assert len(rss) >= 5
    # after the first samples (allocator pools warm up), resident memory stays flat: 0.5 MB over
    # the last ~650 cycles; a leak of one plan copy per cycle (N x 5 doubles = 1.2 kB) would exceed it
    assert rss[-1] - rss[2] < 0.5, rss


def test_the_plant_announces_the_end_and_the_ecu_stops_by_itself_with_no_fault_tail(tmp_path):
    from tools.analyze import analyze
    scenario = _short_scenario(tmp_path, "ends", duration_s=3.0)
    run = run_session("loopback", scenario, "planar", tmp_path / "run", lockstep=True, truth=False)
    assert run["plant"]["plant_state"] == "ENDED"
    assert run["ecu"]["scenario_ended"] is True and run["ecu"]["stop_reason"] is None
    assert run["ecu"]["final_mode"] == "ACTIVE" and run["ecu"]["fault_cycles"] == 0
    frames = [m for m in can.LogReader(run["trace"]) if m.arbitration_id == 0x404]
    rx, states = Receiver(), []
    for m in frames:
        accepted = rx.feed(m, now=m.timestamp)
        states.append(messages.PLANT_STATES[int(accepted[1]["plant_state"])])
    assert states[0] in ("WAITING", "RUNNING") and states[-messages.PLANT_END_REPEATS:] == ["ENDED"] * messages.PLANT_END_REPEATS
    result = analyze(run["trace"])
    assert result["tail_fault_cycles"] == 0 and result["tail_cycles"] == 0
    assert result["timing"]["mode_counts"] == {"ACTIVE": result["cycles"]}


def test_a_fault_tail_after_the_plant_has_stopped_is_counted_apart_from_the_statistics(tmp_path):
    # real time, and an ECU told to stay after the end: it cycles in FAULT until it is stopped
    from tools.analyze import analyze
    scenario = _short_scenario(tmp_path, "tail", duration_s=2.0)
    run = run_session("loopback", scenario, "planar", tmp_path / "run", lockstep=False, truth=False,
                      ecu_args=["--stay-after-end"], ecu_exit_wait_s=1.0)
    result = analyze(run["trace"])
    assert result["tail_cycles"] >= 5 and result["tail_fault_cycles"] >= 3, result["timing"]
    assert "FAULT" not in result["timing"]["mode_counts"]           # the run's statistics stop at the plant's end
    assert result["input_age_ms_p99"] < 35.0 and result["latency_ms_p99"] < 35.0


def test_an_ecu_with_idle_poll_reports_its_pollers_and_leaves_none_behind(tmp_path):
    from dbc.idle_poll import running_pollers
    assert running_pollers() == []
    scenario = _short_scenario(tmp_path, "poll", duration_s=1.5)
    run = run_session("loopback", scenario, "planar", tmp_path / "run", lockstep=True, truth=False,
                      ecu_args=["--idle-poll"])
    assert run["ecu"]["stop_reason"] is None and run["ecu"]["fault_cycles"] == 0
    assert run["ecu"]["rt"]["idle_poll"].startswith("SCHED_IDLE pollers on cpu")
    assert running_pollers() == []
