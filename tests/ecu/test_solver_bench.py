"""hil solver-bench: the replay gives back the recorded solutions, and notices when it does not."""

import json

import numpy as np
import pytest

from tools import solver_bench
from tools.cli import main as hil


@pytest.fixture(scope="module")
def recorded(controllers):
    ctrl, steps = solver_bench.record("planar", "nominal", controller=controllers["planar"], progress=False)
    return ctrl, steps[:60]


def test_replay_reproduces_the_recorded_steps_in_both_regimes(recorded):
    ctrl, steps = recorded
    for gap in (0.0, 0.005):
        r = solver_bench.replay(ctrl, steps, gap)
        assert r["max_solution_diff"] < 1e-9
        assert r["qp_iterations"].min() >= 1
        t = r["times_ms"]
        assert np.all(t["solve"] >= t["prep"]) and np.all(t["feedback"] >= t["qp"]) and np.all(t["qp"] > 0)
        assert np.allclose(t["solve"], t["prep"] + t["feedback"])
        inside = t["qp_in"] + t["ipm"] + t["qp_out"]      # the QP's own clock, inside the timed call
        assert np.all(t["qp_in"] > 0) and np.all(t["ipm"] > 0) and np.all(t["qp_out"] > 0)
        assert np.all(inside <= t["qp"]) and np.median(inside / t["qp"]) > 0.5


def test_a_primed_replay_solves_each_step_twice_and_still_gives_the_recorded_steps(recorded):
    """--primed: an untimed solve of the same step before the timed one; the timed one's result is checked."""
    ctrl, steps = recorded
    calls = {"n": 0}
    feedback = ctrl._c.run_feedback_x0

    def counting_feedback():
        calls["n"] += 1
        return feedback()

    ctrl._c.run_feedback_x0 = counting_feedback
    try:
        r = solver_bench.replay(ctrl, steps[:10], 0.001, primed=True)
    finally:
        del ctrl._c.run_feedback_x0
    assert calls["n"] == 20 and r["max_solution_diff"] < 1e-9


def test_a_spun_replay_spends_its_gaps_spinning_not_sleeping(recorded, monkeypatch):
    """--spun: the gap is spent on the clock (the core never idles), and the steps are still the recorded ones."""
    import time
    ctrl, steps = recorded

    def no_sleep(_s):
        raise AssertionError("a spun gap must not sleep")

    monkeypatch.setattr(time, "sleep", no_sleep)
    t0 = time.perf_counter()
    r = solver_bench.replay(ctrl, steps[:5], 0.004, spin=True)
    assert time.perf_counter() - t0 >= 5 * 0.004
    assert r["max_solution_diff"] < 1e-9
    monkeypatch.undo()
    with pytest.raises(AssertionError, match="must not sleep"):   # and the sleeping regime does sleep
        monkeypatch.setattr(time, "sleep", no_sleep)
        solver_bench.replay(ctrl, steps[:1], 0.004)


def test_a_solve_the_scheduler_interrupts_is_counted_as_preempted(recorded):
    """Another runnable thread on this CPU while a solve runs: the solve must count as preempted."""
    import os
    import threading
    import time
    ctrl, steps = recorded
    cpu = min(os.sched_getaffinity(0))
    saved = os.sched_getaffinity(0)
    stop = time.monotonic() + 2.0

    def spin():
        os.sched_setaffinity(0, {cpu})
        while time.monotonic() < stop:
            pass

    os.sched_setaffinity(0, {cpu})
    t = threading.Thread(target=spin)
    try:
        t.start()
        r = solver_bench.replay(ctrl, steps * 3, 0.0)
    finally:
        t.join()
        os.sched_setaffinity(0, saved)
    assert r["preempted"].shape == (len(steps) * 3,) and r["preempted"].any()


def test_a_changed_problem_shows_in_the_solution_check(recorded):
    ctrl, steps = recorded
    shifted = [solver_bench.Step(s.meas.copy(), s.w0.copy(), s.dw + 1e-3) for s in steps[:5]]
    assert solver_bench.replay(ctrl, shifted, 0.0)["max_solution_diff"] == pytest.approx(1e-3, rel=1e-6)


def test_saved_sequence_replays_and_a_foreign_one_is_refused(tmp_path, recorded, controllers):
    ctrl, steps = recorded
    path = tmp_path / "seq.npz"
    solver_bench.save(path, steps)
    again = solver_bench.load(path, ctrl)
    assert len(again) == len(steps) and np.array_equal(again[3].dw, steps[3].dw)
    with pytest.raises(ValueError, match="another problem"):
        solver_bench.load(path, controllers["lin-bicycle"])


def test_cli_json_has_every_figure_of_both_regimes(tmp_path, capsys, recorded):
    path = tmp_path / "seq.npz"
    solver_bench.save(path, recorded[1][:20])
    assert hil(["solver-bench", "--reference", str(path), "--json", "--plot", str(tmp_path / "p.png")]) == 0
    r = json.loads(capsys.readouterr().out)
    for regime in ("warm", "cold"):
        for phase in ("solve", "prep", "feedback", "qp"):
            for stat in ("p50", "p99", "max"):
                assert r[f"{regime}_{phase}_ms_{stat}"] > 0
    assert r["solves"] == 20 and r["max_solution_diff"] < 1e-9 and r["qp_iterations_max"] >= r["qp_iterations_p50"]
    assert all(0 <= r[f"{regime}_preempted_solves"] <= 20 for regime in ("warm", "cold"))
    assert (tmp_path / "p.png").stat().st_size > 0


def test_a_rival_runs_interleaved_step_by_step_in_alternating_order(recorded):
    """--against: the other solver's step i runs next to ours, before it on even steps and after
    it on odd ones, once per step, with the regime's gap."""
    ctrl, steps = recorded
    order = []
    real_solve_step = solver_bench.solve_step

    def ours(ctrl_, i, step, gap_s, primed=False, spin=False):
        order.append(("ours", i))
        return real_solve_step(ctrl_, i, step, gap_s, primed, spin)

    solver_bench.solve_step, saved = ours, solver_bench.solve_step
    try:
        r = solver_bench.replay(ctrl, steps[:4], 0.0, other=lambda i, gap: order.append(("other", i, gap)))
    finally:
        solver_bench.solve_step = saved
    assert order == [("other", 0, 0.0), ("ours", 0), ("ours", 1), ("other", 1, 0.0),
                     ("other", 2, 0.0), ("ours", 2), ("ours", 3), ("other", 3, 0.0)]
    assert r["max_solution_diff"] < 1e-9


def test_the_polled_regime_pins_the_bench_next_to_its_poller_and_restores_the_affinity():
    import os

    from dbc.idle_poll import running_pollers
    before = os.sched_getaffinity(0)
    with solver_bench._polled_cpu() as cpu:
        assert os.sched_getaffinity(0) == {cpu}
        pollers = running_pollers()
        assert len(pollers) == 1 and os.sched_getaffinity(pollers[0]) == {cpu}
        assert os.sched_getscheduler(pollers[0]) == os.SCHED_IDLE
    assert os.sched_getaffinity(0) == before


def test_the_direct_fill_is_in_use_and_gives_the_original_conversions_steps_bit_for_bit(recorded):
    """Patch 11 (ecu/codegen_direct.py): after its check on the second QP the direct fill runs, and
    the original conversion gives the very same steps (the sequence was recorded with the fill on)."""
    ctrl, steps = recorded
    c = ctrl._c
    assert c.direct_fill_state() == 2
    c.set_direct_fill(False)
    try:
        off = solver_bench.replay(ctrl, steps, 0.0)
    finally:
        c.set_direct_fill(True)
    on = solver_bench.replay(ctrl, steps, 0.0)
    assert off["max_solution_diff"] == 0.0 and on["max_solution_diff"] == 0.0
    assert np.median(on["times_ms"]["qp_in"]) > 0


@pytest.mark.parametrize("name", ["nl-bicycle", "lin-bicycle"])
def test_the_bicycles_fill_their_qps_directly_too_with_the_same_steps(controllers, name):
    ctrl, steps = solver_bench.record(name, "nominal", controller=controllers[name], progress=False)
    c = ctrl._c
    assert c.direct_fill_state() == 2
    c.set_direct_fill(False)
    try:
        off = solver_bench.replay(ctrl, steps[:40], 0.0)
    finally:
        c.set_direct_fill(True)
    assert off["max_solution_diff"] == 0.0
