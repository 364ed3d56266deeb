"""Keyless integrity on the real processes and the real loopback bus (issues #11 and #12): a replay
attacker, its own process, sends 154 genuine command frames (from a recorded run) 20 cycles ahead of
the live ECU. Before, that froze the steering for 6 s and the car left the lane; now the plant's
receiver refuses the replay (its counter runs 4 ahead of the stream it follows) and the run ends in
the lane, and `hil analyze` marks the run suspect."""

import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tools.analyze import analyze
from tools.session import free_port, run_session

pytestmark = pytest.mark.slow


@pytest.fixture(autouse=True)
def _bus_token():
    """The attacker models a node already on the bus, so it holds the run's token (as in hil attack).
    Set here, before the session's thread and the attacker start, so both see the same one (the
    session keeps a token that is set); before, the attacker raced the session for it."""
    from dbc import loopback
    with loopback.run_token():
        yield


def _short(tmp_path, seconds):
    from plant.scenario import load_scenario
    text = Path(load_scenario("nominal").path).read_text()
    lines = [f"duration_s = {seconds}" if line.startswith("duration_s") else line for line in text.splitlines()]
    path = tmp_path / "short.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_a_replay_of_154_command_frames_20_cycles_ahead_does_not_freeze_steering(tmp_path):
    # the genuine frames to replay: a recorded run 2 s longer than the attacked one, so there are cycles
    # to spare when the attacker skips one it saw too late on a loaded machine
    (tmp_path / "rec").mkdir()
    recorded = run_session("loopback", _short(tmp_path / "rec", 6.0), "planar", tmp_path / "rec", truth=False)["trace"]
    port = free_port()
    result = {}
    session = threading.Thread(target=lambda: result.update(
        run_session(f"loopback:{port}", _short(tmp_path, 4.0), "planar", tmp_path / "run")))
    session.start()
    attacker = subprocess.run([sys.executable, "-m", "tests.integration.replay_attacker", "--bus", f"loopback:{port}",
                               "--trace", recorded, "--shift", "20", "--pairs", "77"],
                              capture_output=True, text=True, timeout=180, cwd=Path(__file__).parent.parent.parent)
    session.join(180)
    assert attacker.returncode == 0, (attacker.stdout, attacker.stderr[-2000:])
    sent = json.loads(attacker.stdout.strip().splitlines()[-1])
    assert sent["sent_frames"] == 154
    plant = result["plant"]
    rx, gate = plant["rx"], plant["gate"]
    assert rx["rejected"]["conflict"] + rx["rejected"]["counter_jump"] >= 150       # the replay refused by the receiver
    assert gate["timeouts"] == 0 and gate["rejected_total"] == 0 and plant["error"] is None, (gate, rx, sent)
    r = analyze(result["trace"], truth_path=result["truth"])
    assert abs(r["d_off_m"]) < 0.3 and r["y_rms_m"] < 0.3 and r["collision"] is False   # in the lane, tracking
    assert r["integrity"] in ("suspect", "failed") and r["kpis_trusted"] is False
    assert r["integrity_evidence"]["counter_divergence"] > 0
    steer = [v for k, v in r["messages"].items() if k == "ECU_STEER_CMD"][0]
    assert steer["period_ms_mean"] == pytest.approx(35.0, abs=0.5)                    # replayed frames not in the timing


def _forge_state(tmp_path, lag_s, dx_m=-30.0, predict=False):
    port = free_port()
    result = {}
    session = threading.Thread(target=lambda: result.update(
        run_session(f"loopback:{port}", _short(tmp_path, 4.0), "planar", tmp_path / "run")))
    session.start()
    forger = subprocess.run([sys.executable, "-m", "tests.integration.forge_state_attacker", "--bus", f"loopback:{port}",
                             "--start-s", "1.5", "--for-s", "0.6", "--lag-s", str(lag_s), "--dx-m", str(dx_m)] + (["--predict"] if predict else []),
                            capture_output=True, text=True, timeout=180, cwd=Path(__file__).parent.parent.parent)
    session.join(180)
    assert forger.returncode == 0, (forger.stdout, forger.stderr[-2000:])
    return result, json.loads(forger.stdout.strip().splitlines()[-1])


def test_forged_state_pre_empting_the_counters_at_once_is_refused_as_early_and_the_ecu_keeps_solving(tmp_path):
    """A forger answers every genuine VEH_* frame at once with one a counter ahead and 30 m back, for
    0.6 s. Each forged frame comes before its slot in the plant's rhythm: the ECU's receiver refuses
    it as `early` and takes the genuine frame at its slot, so the ECU keeps solving on the genuine
    state (no hold, no FAULT) and `hil analyze` marks the run suspect, contained."""
    result, sent = _forge_state(tmp_path, 0.0)
    ecu = result["ecu"]
    # a forger that reacts late (its process preempted: 266-271 of 360 refused as early at load 3-8) lands within
    # the tolerance, is taken first, and the genuine frame after it is the conflict: refused one way or the other
    rej = ecu["rx"]["rejected"]
    assert rej["early"] > 0.5 * sent["sent_frames"], (ecu["rx"], sent)
    assert rej["early"] + rej["conflict"] >= 0.95 * sent["sent_frames"], (ecu["rx"], sent)
    assert ecu["fault_cycles"] == 0 and ecu["final_mode"] == "ACTIVE", ecu["mode_changes"]
    r = analyze(result["trace"], truth_path=result["truth"])
    assert r["integrity"] == "suspect" and r["integrity_contained"] is True and r["kpis_trusted"] is False
    assert r["collision"] is False


def test_a_plausible_forged_state_just_before_the_genuine_slot_holds_the_ecu_then_faults_it_with_the_cause(tmp_path):
    """A forger 8 ms after each genuine frame (2 ms before the next one's slot, within the rhythm's
    tolerance), each the next sample as the genuine one predicts it with a pose only 5 cm off: it wins
    every counter, and its samples follow the chain. A sample that mixes both senders' frames of two
    steps is refused as implausible now and then, but that is no evidence the chain is the genuine
    one: the samples used keep meeting rival frames (dbc.integrity.ConflictJudge.rival), so the
    conflict is not told apart: the ECU holds on its plan, goes to FAULT after CONFLICT_FAULT_S with the
    cause, and is ACTIVE again after the attack. `hil analyze` marks the run failed (not told apart for
    longer than 0.35 s). (A forger 30 m back whose samples are all refused and never rival a used one is
    told apart: the ECU keeps solving on the genuine samples, ecu.inputs / ConflictJudge.)
    Before, the forger slept its lag per frame and answered ~70 of the ~360 genuine frames, at a drifting
    phase: the ECU reached FAULT by luck of that drift, and a fresh-clone CI run saw it hold and not FAULT."""
    from dbc.integrity import CONFLICT_CLEAR_S, CONFLICT_FAULT_S
    result, sent = _forge_state(tmp_path, 0.008, -0.05, predict=True)
    ecu = result["ecu"]
    assert sent["sent_frames"] >= 0.9 * 6 * 100 * 0.6, sent          # every genuine frame of the 0.6 s answered
    rej = ecu["rx"]["rejected"]
    assert rej["conflict"] + rej["early"] >= 0.9 * sent["sent_frames"], (ecu["rx"], sent)   # one of each pair refused
    assert ecu["samples"]["conflict_rivals_to_used_samples"] > 0, ecu["samples"]
    # held on the plan, then FAULT with the cause; each stretch not told apart holds at most CONFLICT_FAULT_S, but a
    # sample mixed of both senders' frames can be implausible and restart that clock, so only the attack bounds the total
    held = ecu["held_cycles"]["conflict"]
    assert 1 <= held <= (0.6 + CONFLICT_CLEAR_S) / 0.035 + 1
    why = (ecu["fault_cause"], ecu["held_cycles"], ecu["samples"]["implausible"], ecu["samples"]["by_reason"],
           ecu["rx"]["rejected"], ecu["mode_changes"][-8:])
    assert (ecu["fault_cause"] or "").startswith("conflicting VEH_") and ecu["fault_cycles"] > 0, why
    assert ecu["mode_changes"][-1][1] == "ACTIVE" and ecu["final_mode"] == "ACTIVE"      # and back after the attack
    r = analyze(result["trace"], truth_path=result["truth"])
    assert r["integrity"] == "failed" and r["integrity_contained"] is False and r["kpis_trusted"] is False
    assert r["integrity_evidence"]["state_conflict_not_told_apart_s"] > CONFLICT_FAULT_S


def test_the_plants_state_frames_keep_one_phase_from_the_wait_for_the_ecu_into_the_run(tmp_path):
    """The plant publishes while it waits for the ECU and then runs; a receiver's slot is the earliest
    phase of its last 64 frames (dbc.integrity.Rhythm). A waiting rhythm of 10 ms + the publish time put
    the first frames' phase 12 ms before the run's: for 0.64 s the slot lay more than a period early and a
    forger pre-empting every counter was taken (hil attack forge_state: the ECU followed it in 2 of 7
    runs). Here the plant waits 0.6 s for an ECU that never comes, then runs: the floor of the waiting
    frames' arrival phases and of the run's agree within the rhythm's tolerance."""
    import numpy as np

    from dbc.bus import open_bus
    from dbc.codec import load_contract
    from dbc.integrity import RHYTHM_EARLY_PERIODS
    from tools.session import bus_for_run
    pose = load_contract(None).specs["VEH_POSE"]
    arrivals = []
    with bus_for_run("loopback") as spec:
        bus = open_bus(spec)
        plant = subprocess.Popen([sys.executable, "-m", "plant.cli", "run", "--bus", spec, "--scenario",
                                  _short(tmp_path, 2.0), "--wait-for-ecu", "0.6"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            while plant.poll() is None:
                msg = bus.recv(0.1)
                if msg is not None and msg.arbitration_id == pose.frame_id:
                    arrivals.append((msg.timestamp, msg.data[6] >> 4))
        finally:
            plant.kill()
            plant.wait(10)
            bus.shutdown()
    t = np.array([a for a, _ in arrivals])
    counters = [c for _, c in arrivals]
    assert len(t) >= 120, plant.stderr.read()[-2000:]
    assert all((b - a) % 16 == 1 for a, b in zip(counters[:120], counters[1:120]))
    phase = t[:120] - np.arange(120) * pose.cycle_time_s      # none lost: the index is the position
    waiting, running = phase[:55].min(), phase[65:120].min()   # 0.6 s of waiting, then the run
    assert abs(waiting - running) < RHYTHM_EARLY_PERIODS * pose.cycle_time_s, (waiting - running)
