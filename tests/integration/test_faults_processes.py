"""Faults on the real processes and the real bus (issue #11): the fault gateway between them,
a killed bus server, a killed plant. Real time, so each test takes ~10-20 s."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dbc.bus import BUS_GIVE_UP_S
from dbc.busenv import free_port, start_loopback_server
from ecu.runtime import PLANT_GONE_EXIT_S
from tools.fault_campaign import _trace_figures
from tools.session import run_session

pytestmark = pytest.mark.slow


def _short(tmp_path, seconds):
    from plant.scenario import load_scenario
    text = Path(load_scenario("nominal").path).read_text()
    lines = [f"duration_s = {seconds}" if line.startswith("duration_s") else line for line in text.splitlines()]
    path = tmp_path / "short.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_veh_frames_lost_through_the_gateway_do_not_fault_the_ecu(tmp_path):
    run = run_session("loopback", _short(tmp_path, 4.0), "planar", tmp_path / "run", faults="drop=VEH_*:0.10", seed=3)
    gateway, ecu, plant = run["gateway"], run["ecu"], run["plant"]
    dropped = gateway["faults_total"]["drop"]
    assert 0.07 < dropped / (dropped + gateway["forwarded"]["plant->ecu"]) < 0.13 * 6 / 10 + 0.07
    assert set(gateway["faults"]["drop"]) <= {"VEH_TIME", "VEH_DYN", "VEH_POSE", "VEH_STEER_ACC", "VEH_BRAKE", "VEH_WHEEL"}
    assert ecu["samples"]["predicted"] > 50                  # samples with a lost frame were built, not voided
    # a sample is void only when one message was lost 3 times in a row (p = 1e-3 per message and sample);
    # two voids in a row (4 losses, ~40 % of runs) leave the ECU 30-40 ms without a snapshot: that is bridged
    # by the last feasible plan up to STATE_HOLD_S = 70 ms (FALLBACK, held_cycles.stale), so no FAULT cycle
    voided = ecu["samples"]["voided"]
    assert voided < 0.02 * ecu["snapshots"]
    assert _trace_figures(run["trace"])["fault_cycles"] == 0 and ecu["fault_cycles"] == 0
    assert ecu["held_cycles"]["stale"] <= 3 and ecu["held_cycles"]["conflict"] == 0
    assert plant["gate"]["timeouts"] == 0 and plant["error"] is None


def test_a_killed_bus_server_is_reported_in_one_line_and_both_stop_non_zero_with_summaries(tmp_path):
    run = run_session("loopback", _short(tmp_path, 6.0), "planar", tmp_path, kill_bus_at_s=1.0,
                      from_scenario_start=True, ecu_exit_wait_s=10.0)
    ev, ecu, plant = run["events"], run["ecu"], run["plant"]
    assert run["ecu_returncode"] == 1 and run["plant_returncode"] == 1
    assert "given up" in ecu["stop_reason"] and "given up" in plant["error"]
    assert ecu["bus"]["failures"] and plant["bus"]["failures"] and ecu["fault_cause"].startswith("bus down")
    for proc in ("ecu", "plant"):
        exit_after = ev[f"{proc}_exit_monotonic"] - ev["bus_kill_monotonic"]
        assert BUS_GIVE_UP_S <= exit_after < BUS_GIVE_UP_S + 2.0, (proc, exit_after)
        text = (tmp_path / f"{proc}.txt").read_text()
        assert "Traceback" not in text
        failed = [line for line in text.splitlines() if " failed (" in line]
        assert len(failed) == 1 and "reconnecting for up to" in failed[0]
    # the plant went to the safe state at once: the gate released within a tick of the failure
    release = plant["t0_monotonic"] + plant["gate"]["release_times_s"][0]
    assert -0.001 <= release - ev["bus_kill_monotonic"] < 0.105      # the kill instant is taken after kill() returned


def test_truth_survives_kill_9_of_the_plant_and_the_ecu_stops_when_it_is_gone(tmp_path):
    port = free_port()
    server = start_loopback_server(port)
    bus = f"loopback:{port}"
    ecu = subprocess.Popen([sys.executable, "-m", "ecu.cli", "run", "--bus", bus, "--summary", str(tmp_path / "ecu.json")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    plant = subprocess.Popen([sys.executable, "-m", "plant.cli", "run", "--bus", bus, "--scenario", "nominal",
                              "--truth", str(tmp_path / "truth.csv")], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
    try:
        assert "plant: nominal" in plant.stderr.readline()
        assert "scenario starts" in plant.stderr.readline()
        time.sleep(3.0)
        plant.send_signal(signal.SIGKILL)
        plant.wait(5)
        killed = time.monotonic()
        rows = (tmp_path / "truth.csv").read_text().splitlines()
        sim_end = float(rows[-1].split(",")[0])
        assert sim_end > 3.0 - 1.0 - 0.3, sim_end         # at most the last second lost (plus start-up slack)
        out, err = ecu.communicate(timeout=PLANT_GONE_EXIT_S + 10)
        assert time.monotonic() - killed < PLANT_GONE_EXIT_S + 2.0
        assert ecu.returncode == 1 and "plant silent for more than" in err
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["stop_reason"].startswith("plant silent") and summary["fault_cycles"] > 100
    finally:
        for p in (plant, ecu, server):
            if p.poll() is None:
                p.kill()
                p.wait(5)


def test_sigterm_after_a_bus_failure_still_writes_the_summary(tmp_path):
    port = free_port()
    server = start_loopback_server(port)
    plant = subprocess.Popen([sys.executable, "-m", "plant.cli", "run", "--bus", f"loopback:{port}", "--lockstep",
                              "--bus-give-up-s", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "plant: nominal" in plant.stderr.readline()
        server.kill()
        server.wait(5)
        assert " failed (" in plant.stderr.readline()
        plant.send_signal(signal.SIGTERM)
        out, err = plant.communicate(timeout=10)
        assert plant.returncode == 1 and "Traceback" not in err
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["bus"]["down"] and "bus" in summary["error"]
    finally:
        for p in (plant, server):
            if p.poll() is None:
                p.kill()
                p.wait(5)
