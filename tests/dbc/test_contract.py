"""The DBC is the whole contract: it must load strictly and carry everything the
project relies on (cycle times, E2E data ids, comments, SI units)."""

import subprocess
import sys

import cantools
import pytest

from dbc import DBC_PATH
from dbc.codec import Contract, ContractError
from tools.dbc_report import frame_bits_worst_case, report


def test_loads_strictly_and_dumps_cleanly():
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    assert {n.name for n in db.nodes} == {"ECU", "PLANT"}
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(DBC_PATH)], capture_output=True, text=True, check=True)
    assert "ECU_STEER_CMD" in out.stdout and not out.stderr


def test_every_periodic_message_is_protected_commented_and_timed():
    contract = Contract()
    for spec in contract.specs.values():
        message = spec.db_message
        assert spec.cycle_time_s, f"{spec.name} has no GenMsgCycleTime"
        assert spec.data_id, f"{spec.name} is not E2E protected"
        assert message.comment, f"{spec.name} has no comment"
        for signal in message.signals:
            assert signal.comment, f"{spec.name}.{signal.name} has no comment"
    data_ids = [s.data_id for s in contract.specs.values()]
    assert len(set(data_ids)) == len(data_ids), "E2E data ids must be unique per message"


def test_commands_and_states_cover_what_the_nmpc_needs():
    contract = Contract()
    signals = {s.name for spec in contract.specs.values() for s in spec.db_message.signals}
    needed = {"vx", "vy", "yaw_rate", "yaw", "x", "y", "road_wheel_angle", "ax", "ay", "drive_torque", "plant_step",
              "road_wheel_angle_cmd", "ecu_mode", "deadline_miss_count", "overrun_count", "fallback_cycle_count",
              "solver_status", "sqp_iterations", "solve_time", "stale_input_count", "rejected_frame_count",
              "scenario_id", "lead_rear_x", "mu_nominal", "y_ref"}
    needed |= {f"{kind}_{w}" for kind in ("brake_torque_cmd", "brake_torque", "wheel_speed") for w in ("fl", "fr", "rl", "rr")}
    assert needed <= signals, needed - signals
    cmd = contract.spec("ECU_BRAKE_CMD").db_message
    assert cmd.get_signal_by_name("brake_torque_cmd_fl").maximum == 4900
    assert cmd.get_signal_by_name("brake_torque_cmd_rr").maximum == 1610


def test_bus_load_under_40_percent_and_nothing_unprotected():
    result = report()
    assert result["bus_load_pct"] < 40.0
    assert result["unprotected"] == []


def test_frame_bits_match_the_classic_can_worst_case():
    # 8-byte standard frame: 111 bits unstuffed, 24 stuff bits worst case (Davis et al. 2007)
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_worst_case(0) == 47 + 8


def test_missing_or_broken_dbc_gives_one_line_error(tmp_path):
    with pytest.raises(ContractError, match="not found"):
        Contract(tmp_path / "nope.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text(DBC_PATH.read_text().replace("BO_ 256 ECU_BRAKE_CMD: 8 ECU", "BO_ 256 ECU_BRAKE_CMD: 2 ECU"))
    with pytest.raises(ContractError) as err:
        Contract(bad)
    assert "\n" not in str(err.value)


def test_the_mode_and_status_enums_are_the_dbcs_value_tables():
    from dbc.messages import PLANT_STATES, BusSolverStatus, EcuMode
    db = cantools.database.load_file(str(DBC_PATH), strict=True)

    def table(message, signal):
        return {int(value): str(name) for value, name in db.get_message_by_name(message).get_signal_by_name(signal).choices.items()}

    assert table("ECU_STATUS", "ecu_mode") == {m.value: m.name for m in EcuMode}
    assert table("ECU_STATUS", "solver_status") == {s.value: s.name for s in BusSolverStatus}
    assert table("PLANT_STATUS", "plant_state") == dict(enumerate(PLANT_STATES))
