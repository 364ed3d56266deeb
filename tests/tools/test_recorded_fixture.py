"""The analyser on a real recorded trace: tests/fixtures/nominal_short.log.gz was recorded
with `hil record` from a real-time run of the plant and ECU processes on the loopback bus
(the nominal scenario cut to 3.6 s; tools/session.run_session), then gzipped."""

from pathlib import Path

import can
import cantools
import pytest

from dbc import DBC_PATH
from tools.analyze import analyze

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "nominal_short.log.gz"


@pytest.fixture(scope="module")
def result():
    return analyze(FIXTURE)


def _last(name, signal):
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    frame_id = db.get_message_by_name(name).frame_id
    values = [db.decode_message(m.arbitration_id, m.data)[signal] for m in can.LogReader(str(FIXTURE))
              if m.arbitration_id == frame_id]
    return values[-1]


def test_recorded_trace_decodes_cleanly_with_its_scenario(result):
    assert result["bad_frames"] == 0
    assert result["scenario"]["speed_set_mps"] == pytest.approx(25.0)
    assert result["scenario"]["mu_nominal"] == pytest.approx(0.9)
    assert result["scenario"]["duration_s"] == pytest.approx(3.6)


def test_timing_from_the_trace_agrees_with_the_ecu_counters_in_it(result):
    assert 100 <= result["cycles"] <= 125   # 3.6 s of 35 ms cycles, plus INIT before the plant starts and FAULT after it stops
    assert result["deadline_misses"] == _last("ECU_COUNTERS", "deadline_miss_count")
    assert result["fallback_cycles"] == _last("ECU_COUNTERS", "fallback_cycle_count")
    assert abs(result["period_ms_mean"] - 35.0) < 0.35


def test_control_kpis_of_the_cut_short_lane_change(result):
    assert result["collision"] is False
    assert result["dtc_m"] > 0.3                              # it passed the lead's rear with room
    assert 0.0 < result["y_rms_m"] < 0.2                     # it tracked the 3.5 m reference
    assert result["ay_max_mps2"] > 3.0                       # an evasive manoeuvre, not a drift
