"""Rolling counters (DBC CounterMode): packed mod 2^length by the Packer, counted modulo by the
analysis, for every cumulative counter of the ECU's status frames, across its wrap."""

import can
import pytest

from dbc.codec import Packer, counter_mode, load_contract
from tools.analysis.decoding import decode
from tools.analysis.timing import _increments, ecu_timing

COUNTERS = {"deadline_miss_count": 10, "overrun_count": 10, "fallback_cycle_count": 10, "stale_input_count": 10,
            "rejected_frame_count": 12}


def test_the_dbc_says_which_counters_roll_over_and_which_saturate():
    c = load_contract()
    for name, bits in COUNTERS.items():
        assert c.rollover[("ECU_COUNTERS", name)] == 2 ** bits
    assert c.rollover[("ECU_TIMING", "solver_failure_count")] == 1024
    assert c.rollover[("ECU_STATUS", "ecu_cycle")] == c.rollover[("ECU_STEER_CMD", "ecu_cycle")] == 65536
    status = c.spec("ECU_STATUS").db_message
    assert counter_mode(status.get_signal_by_name("consecutive_misses")) == "Saturating"
    assert ("ECU_STATUS", "consecutive_misses") not in c.rollover


def test_increments_count_a_wrap_as_one_and_never_negative():
    assert _increments([1022, 1023, 0, 1, 1], 1024) == 3
    assert _increments([5, 5, 5], 1024) == 0
    assert _increments([4094, 2], 4096) == 4
    assert _increments([14, 15, 15], None) == 1               # a saturating one: rises only


def _frames(totals, start_cycle):
    """Telemetry frames as the ECU packs them (ecu/runtime.py _telemetry), one set per cycle."""
    p, t, out = Packer(), 0.0, []
    for i, n in enumerate(totals):
        k = start_cycle + i
        for frame in (
                p.pack("ECU_STATUS", {"ecu_mode": 1, "solver_status": 0, "sqp_iterations": 1, "qp_iterations": 5,
                                      "solve_time": 0.001, "ecu_cycle": k, "consecutive_misses": min(n, 99)}, saturate=True),
                p.pack("ECU_COUNTERS", {name: n for name in COUNTERS}, saturate=True),
                p.pack("ECU_TIMING", {"solver_failure_count": n, "max_lateness": 0.0, "cycle_latency": 0.002,
                                      "input_age": 0.003, "wakeup_lateness": 0.0}, saturate=True)):
            frame.timestamp = t
            out.append(frame)
        t += 0.035
    return out


@pytest.mark.parametrize("start", [1015, 4085])
def test_the_analysis_counts_every_counter_through_its_wrap(start):
    totals = [start + i for i in range(20)]                    # one event per cycle, across 1024 (and 4096)
    decoded = decode(_frames(totals, 65530), load_contract())
    assert decoded.receiver["rejected_total"] == 0             # every wrapped value passes the receive checks
    timing = ecu_timing(decoded, 0.0)
    for key in ("deadline_misses", "overruns", "fallback_cycles", "stale_inputs", "rejected_frames", "solver_failures"):
        assert timing[key] == 19, key
    assert timing["cycles"] == 20 and timing["skipped_cycles"] == 0     # ecu_cycle 65,535 -> 0 unwrapped
    assert timing["ecu_cycle_last"] - timing["ecu_cycle_first"] == 19
    assert timing["consecutive_misses_max"] == 15               # saturated, as the DBC says


def test_a_frame_time_wraps_as_the_odometer_does():
    raw = Packer().pack("ECU_COUNTERS", {name: 1024 + 7 for name in COUNTERS})
    values = load_contract().decode_raw(raw.arbitration_id, raw.data)
    assert values["deadline_miss_count"] == 7 and values["rejected_frame_count"] == 1031
    assert isinstance(raw, can.Message)
