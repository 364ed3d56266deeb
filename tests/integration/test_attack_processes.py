"""Issue #12 on real processes and the real loopback bus: with the SecOC profile on, an attacker
process on the same bus (without the key) gets no forged command applied and no forged state used,
the genuine stream verifies, and `hil analyze --key-file` counts the attack as authentication
failures. Without keys, forged commands that pre-empt the ECU's are refused by the rhythm rule.
Real time, ~12 s per case."""

import json

import pytest

from dbc import secoc
from tools import attack
from tools.analyze import analyze

pytestmark = pytest.mark.slow


def test_secure_forged_commands_are_never_applied(tmp_path):
    row = attack.run_case("forge_brake_steer", True, tmp_path)
    assert row["ok"], row["error"]
    assert row["injected"] > 50 and row["forged_applied"] == 0
    assert row["collision"] is False and row["detected"] is True
    run = tmp_path / "runs" / "forge_brake_steer"
    plant = json.loads((run / "plant.json").read_text())
    assert plant["secoc"]["verified"]["ECU_CMD_AUTH"] > 150          # the genuine commands went through
    assert plant["secoc"]["failures_total"] > 50                       # the forged ones did not
    assert plant["gate"]["accepted"] > 150
    ecu = json.loads((run / "ecu.json").read_text())
    assert ecu["samples"]["secoc"]["verified"]["VEH_AUTH"] > 500 and ecu["fault_cycles"] == 0
    # the trace with the key: the attack counted, the authenticated stream whole; no key: no 'auth'
    key = secoc.keygen(tmp_path / "other-key")
    wrong = analyze(run / "trace.log", key_file=key)["auth"]
    assert wrong["integrity"] == "failed" and not wrong["verified"]
    assert analyze(run / "trace.log")["auth"] is None
    assert row["integrity"] in ("ok", "suspect")


def test_secure_forged_state_is_never_used(tmp_path):
    row = attack.run_case("forge_state", True, tmp_path)
    assert row["ok"], row["error"]
    # a real attack: 50 forged samples at least (up to 500 in 5 s; 159 on a machine at load 16)
    assert row["injected"] > 300 and row["forged_applied"] == 0 and row["collision"] is False
    assert (row["integrity"], row["detected"]) == ("ok", True)
    details = json.loads((tmp_path / "runs" / "forge_state" / "ecu.json").read_text())["samples"]["secoc"]
    assert details["failures"]["unauthenticated"] > 300


def test_keyless_forged_brake_and_steer_commands_are_refused_as_early_and_the_lane_change_goes_on(tmp_path):
    """Without keys: the forger answers every genuine command with the next cycle's, ramping to full lock
    and front-left brake. Its commands come before their slot in the ECU's rhythm: the plant's receiver
    refuses them as `early` (dbc.integrity.Rhythm), the gate applies the ECU's commands only, the lane
    change happens, and the run is marked suspect (detected and contained)."""
    row = attack.run_case("forge_brake_steer", False, tmp_path)
    assert row["ok"], row["error"]
    assert row["injected"] > 200 and row["forged_applied"] == 0 and row["collision"] is False
    assert (row["integrity"], row["detected"]) == ("suspect", True)
    plant = json.loads((tmp_path / "runs" / "forge_brake_steer" / "plant.json").read_text())
    assert plant["rx"]["rejected"]["early"] > 200 and plant["gate"]["timeouts"] == 0
