"""Set 6 report section: the goal check on hand-made results."""

from tools.report_limit import limit_set_section, limit_set_table


def _run(scn, ctrl, dtc, mp, col=False):
    return {"ok": True, "set": 6, "scenario": scn, "controller": ctrl, "dtc_m": 0.0 if col else dtc,
            "collision": col, "overshoot_pct": mp, "wheel_lock_events": 0,
            "scenario_info": {"speed_set_mps": 100 / 3.6, "mu_nominal": 0.5, "c2_mps2": 8.0}}


def test_goal_check_counts_best_collisions_and_overshoot(tmp_path):
    runs = [_run("a", "planar", 0.8, 2.0), _run("a", "nl-bicycle", 0.6, 1.0), _run("a", "lin-bicycle", 0.5, 1.0),
            # NMPC collides where the linear MPC does not: goal 1 missed, DTC 0 is not best
            _run("b", "planar", 0.0, 3.0, col=True), _run("b", "nl-bicycle", 0.0, 1.0, col=True),
            _run("b", "lin-bicycle", 0.3, 12.0),
            # overshoot 12 %: goal 2 missed; still the best DTC
            _run("c", "planar", 0.9, 12.0), _run("c", "nl-bicycle", 0.7, 1.0), _run("c", "lin-bicycle", 0.9, 1.0),
            _run("d", "planar", 0.9, 1.0), {"ok": False, "scenario": "d", "controller": "nl-bicycle", "set": 6}]
    rows, check = limit_set_table(runs)
    assert [r["scenario"] for r in rows] == ["a", "b", "c"]
    assert check["nmpc_best"] == 2                      # a, and c (a tie counts as best)
    assert check["collision_goal_missed"] == ["b"]
    assert check["overshoot_goal_missed"] == ["c"]
    assert check["incomplete"] == ["d"]
    assert check["collisions"] == {"planar": 1, "nl-bicycle": 1, "lin-bicycle": 0}
    lines = limit_set_section(runs, tmp_path)
    assert (tmp_path / "set6.png").stat().st_size > 0
    text = "\n".join(lines)
    assert "missed in b" in text and "2 of 3 (missed)" in text


def test_no_set6_runs_no_section(tmp_path):
    assert limit_set_section([_run("a", "planar", 0.8, 2.0) | {"set": 4}], tmp_path) == []
