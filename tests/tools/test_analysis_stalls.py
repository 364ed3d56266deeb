"""tools/analysis/health.misses_with_plant_stalls: a deadline miss is put beside a stall of the
plant when the plant's state samples had a gap over the missed cycle (hand-made timelines)."""

from types import SimpleNamespace

import numpy as np

from dbc.messages import BusSolverStatus
from tools.analysis.health import misses_with_plant_stalls


def _status(times_and_codes):
    return SimpleNamespace(status=[(t, {"solver_status": int(code)}) for t, code in times_and_codes])


def test_a_miss_in_a_plant_gap_counts_and_one_in_steady_samples_does_not():
    t = np.arange(0.0, 2.0, 0.010)
    t = np.concatenate([t[t < 1.0], t[t >= 1.030]])     # the plant silent from 0.99 to 1.03 s
    st = {"t_bus": t}
    decoded = _status([(0.5, BusSolverStatus.TIMEOUT),    # plant steady: the ECU's own
                       (1.02, BusSolverStatus.TIMEOUT),   # its cycle (0.985-1.02 s) overlaps the gap
                       (1.5, BusSolverStatus.OK)])
    assert misses_with_plant_stalls(decoded, st) == {"deadline_misses": 2, "with_plant_stall": 1, "plant_stalls": 1}


def test_a_gap_that_ended_before_the_missed_cycle_began_does_not_count():
    t = np.concatenate([np.arange(0.0, 1.0, 0.010), np.arange(1.030, 2.0, 0.010)])
    decoded = _status([(1.10, BusSolverStatus.TIMEOUT)])   # cycle 1.065-1.10 s, gap over at 1.03 s
    assert misses_with_plant_stalls(decoded, {"t_bus": t})["with_plant_stall"] == 0


def test_no_state_samples_leaves_the_attribution_unknown():
    decoded = _status([(1.0, BusSolverStatus.TIMEOUT)])
    assert misses_with_plant_stalls(decoded, None) == {"deadline_misses": 1, "with_plant_stall": None, "plant_stalls": None}
