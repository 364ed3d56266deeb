"""Long runs: the track over several simulated minutes (lockstep, faster than real time) with the
ECU's cycle number crossing 65,535 -> 0 and memory flat across it, and the ECU's counters started
just below their rollover points and run across them, the analysis counting through every wrap."""

import json

import can
import numpy as np
import pytest

from dbc.codec import Receiver, load_contract
from plant.scenario import load_scenario
from tools.analyze import analyze
from tools.session import run_session
from tools.soak import soak

pytestmark = pytest.mark.slow

CYCLE_WRAP = 65536
COUNTER_START = 4090          # 10-bit counters at 4090 mod 1024 = 1018, the 12-bit one at 4090: all just below a wrap
TRACK_S = 240.0               # four simulated minutes: ~19 manoeuvres, the 4-bit frame_seq wraps too


def _raw(trace, message: str, signal: str) -> np.ndarray:
    """The values of a signal as they crossed the bus (decoded, every receive check passed)."""
    rx, out = Receiver(), []
    for frame in can.LogReader(str(trace)):
        accepted = rx.feed(frame, now=frame.timestamp)
        if accepted and accepted[0] == message:
            out.append(int(accepted[1][signal]))
    return np.asarray(out)


def _wrapped(values) -> bool:
    return bool(np.any(np.diff(values) < 0))


def test_a_long_lockstep_track_crosses_the_cycle_wrap_with_flat_memory_and_no_collision(tmp_path):
    first = CYCLE_WRAP - 3000      # the wrap ~105 s into the run
    r = soak(TRACK_S, tmp_path / "soak", bus="loopback", lockstep=True, progress=False, plots=False,
             ecu_args=("--first-cycle", str(first)))
    assert r["stop_reason"] is None and r["plant_error"] is None and r["ecu_stopped_at_scenario_end"]
    assert r["cycles"] >= TRACK_S / 0.035 - 2
    assert r["fault_cycles"] == 0 and r["fallback_cycles"] == 0
    # every manoeuvre of the track done, left and right alternating, none hit its lead
    assert r["rebases"] >= 16 and r["manoeuvres"] >= r["rebases"]
    assert r["collisions"] == 0 and r["dtc_m"]["min"] > 0.3
    a = r["analysis"]
    cycles = _raw(r["trace"], "ECU_STATUS", "ecu_cycle")
    assert cycles[0] == first and _wrapped(cycles)          # 65,535 -> 0 on the bus ...
    assert a["cycles"] == r["cycles"] and a["bad_frames"] == 0 and a["lost_frames"] == 0
    timing = json.loads((tmp_path / "soak" / "analysis.json").read_text())["timing"]
    assert timing["skipped_cycles"] == 0                    # ... and unwrapped as +1, not a jump
    assert timing["ecu_cycle_last"] - timing["ecu_cycle_first"] == r["cycles"] - 1
    frames = _raw(r["trace"], "VEH_TIME", "frame_seq")
    assert _wrapped(frames)                                 # the 4-bit frame number wrapped as well
    # memory across the wrap: the ECU's per-minute RSS flat after its first minute
    assert r["minutes"] >= 4
    assert abs(r["rss_growth_mb"]["ecu"]) < 1.0, r["rss_growth_mb"]
    assert abs(r["rss_growth_mb"]["plant"]) < 1.0, r["rss_growth_mb"]


def test_every_ecu_counter_crosses_its_rollover_and_the_analysis_counts_through_it(tmp_path):
    """Real time for 8 s with faults that move every counter the bus can be made to move:
    injected solve delays (deadline misses, fallback cycles), injected solver failures, bursts of
    lost state frames (stale inputs) and corrupted state frames (rejected frames). Counters start
    just below their wrap points; each must wrap on the bus and the analysis must count exactly
    what the ECU counted."""
    text = load_scenario("nominal").path
    src = open(text).read().replace("duration_s = 7.0", "duration_s = 8.0")
    path = tmp_path / "wrap.toml"
    path.write_text(src)
    first = CYCLE_WRAP - 60
    run = run_session("loopback", str(path), "planar", tmp_path / "run",
                      ecu_args=("--first-cycle", str(first), "--counter-start", str(COUNTER_START),
                                "--inject-delay-ms", "15", "--inject-delay-every", "9",
                                "--inject-failure-every", "7"),
                      faults="burst=VEH_*:10@0.7s,flip=VEH_DYN:1e-3", seed=3)   # 100 ms gaps: past the ECU's 70 ms hold (STATE_HOLD_S), so stale
    ecu = run["ecu"]
    trace = run["trace"]
    a = analyze(trace)
    cycles = _raw(trace, "ECU_STATUS", "ecu_cycle")
    assert cycles[0] == first % CYCLE_WRAP and _wrapped(cycles)
    assert a["cycles"] == ecu["cycles"] and a["timing"]["skipped_cycles"] == 0
    rollover = load_contract().rollover
    checks = {   # signal -> (the ECU summary's count, the analysis's count)
        "deadline_miss_count": (ecu["deadline_misses"], a["deadline_misses"]),
        "fallback_cycle_count": (ecu["fallback_cycles"], a["fallback_cycles"]),
        "stale_input_count": (ecu["stale_input_cycles"], a["timing"]["stale_inputs"]),
        "rejected_frame_count": (ecu["rejected_frames"], a["timing"]["rejected_frames"]),
        "solver_failure_count": (ecu["solver_failures"], a["timing"]["solver_failures"]),
    }
    for signal, (counted, analysed) in checks.items():
        message = "ECU_TIMING" if signal == "solver_failure_count" else "ECU_COUNTERS"
        raw = _raw(trace, message, signal)
        modulo = rollover[(message, signal)]
        before = (int(raw[0]) - COUNTER_START) % modulo      # counted before the first frame (e.g. rejections at start-up)
        assert before < 6, (signal, raw[0])                  # so the run started just below the wrap
        assert counted - before > modulo - int(raw[0]), (signal, counted)        # enough events to cross
        assert _wrapped(raw), signal                                           # it rolled over on the bus
        assert raw.min() >= 0 and raw.max() < modulo, signal
        # no negative, no huge jump: exact for the counters that move only in a cycle; frames rejected after the
        # ECU's last cycle (a few, as the plant stops) are in its summary but in no ECU_COUNTERS frame
        late = 6 if signal == "rejected_frame_count" else 0
        assert counted - before - late <= analysed <= counted - before, (signal, analysed, counted)
