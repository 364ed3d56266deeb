"""Scenario files: all load, names and ids, geometry on the bus, one-line errors for bad input."""

import math
import shutil

import pytest

from dbc.contract import ScenarioInfo
from dbc.reference import logistic_slope_for_c2
from plant.scenario import SCENARIO_DIR, ScenarioError, list_scenarios, load_scenario

PAPER_RUNS = (
    [f"set1_v{v:03d}" for v in (75, 80, 85, 90, 95, 100)]
    + [f"set2_mu{m:02d}" for m in (5, 6, 7, 8, 9, 10)]
    + [f"set3_w{w:02d}" for w in (0, 10, 30, 50, 70)]
    + [f"set4_c2_{c:02d}" for c in (50, 40, 30, 20, 10, 5)]
    + ["prebrake"]
)
SET6_RUNS = [f"set6_v{v:03d}_mu{m:02d}_c2_{c:02d}" for v in (80, 100) for m in (5, 7, 9) for c in (6, 8, 10)]
PAPERFIT_RUNS = (["paperfit_nominal"] + [f"paperfit_s1_v{v:03d}" for v in (75, 80, 85, 90, 95, 100)]
                 + [f"paperfit_s2_mu{m:02d}" for m in (5, 6, 7, 8, 9, 10)]
                 + [f"paperfit_s3_w{w:02d}" for w in (0, 10, 30, 50, 70)]
                 + [f"paperfit_s4_c2_{c:02d}" for c in (50, 40, 30, 20, 10, 5)])
K_NOMINAL = logistic_slope_for_c2(5.0, 25.0, 3.5)


def test_list_has_24_paper_runs_nominal_the_18_limit_runs_and_the_paper_fit_family():
    names = list_scenarios()
    assert sorted(PAPER_RUNS + ["nominal", "track"] + SET6_RUNS + PAPERFIT_RUNS) == names
    assert len(names) == 25 + 18 + 24 + 1


def test_set6_values_and_scaled_geometry():
    """Set 6: the file name's speed, mu and C2; k from C2 and the gap scaled by k_nom / k (Set 4's rule)."""
    for name in SET6_RUNS:
        sc = load_scenario(name)
        v, m, c = int(name[6:9]), int(name[12:14]), int(name[-2:])
        assert sc.set_id == 6 and sc.ref_slope_mode == "from_c2"
        assert sc.speed_set_mps == pytest.approx(v / 3.6) and sc.mu == pytest.approx(m / 10) and sc.c2_mps2 == c
        k = logistic_slope_for_c2(c, 25.0, 3.5)
        assert sc.ref_slope_per_m == pytest.approx(k)
        assert sc.trigger_gap_m == pytest.approx(30.0 * K_NOMINAL / k)
    assert len({load_scenario(n).scenario_id for n in SET6_RUNS}) == 18


@pytest.mark.parametrize("name", PAPER_RUNS + ["nominal"] + SET6_RUNS + PAPERFIT_RUNS)
def test_every_file_loads_and_has_consistent_bus_geometry(name, params):
    sc = load_scenario(name)
    info = sc.bus_info(params)
    assert isinstance(info, ScenarioInfo)
    assert all(math.isfinite(v) for v in vars(info).values() if isinstance(v, float))
    front_bumper_at_trigger = info.trigger_x_m + params.lf_m + params.front_overhang_m
    gap = info.lead_rear_x_m - front_bumper_at_trigger
    ratio = K_NOMINAL / info.ref_slope_per_m
    if sc.set_id == 7:
        # paper-fit: k from the scaled C2; the gap is 30 m at the fitted nominal k and scales like Set 4
        k_fit_nominal = logistic_slope_for_c2(load_scenario("paperfit_nominal").c2_mps2, 25.0, 3.5)
        assert gap * info.ref_slope_per_m == pytest.approx(30.0 * k_fit_nominal, rel=1e-5)   # file rounded to 1e-4 m
    elif sc.set_id in (4, 6):
        # Sets 4 and 6: k from C2, gap and x_c stretched by k_nom/k (paths are scaled copies)
        assert info.ref_slope_per_m == pytest.approx(logistic_slope_for_c2(info.c2_mps2, 25.0, 3.5))
        assert gap == pytest.approx(30.0 * ratio, abs=1e-9)
        assert info.ref_inflection_x_m - info.trigger_x_m == pytest.approx(26.0 * ratio, abs=1e-9)
    else:
        assert info.ref_slope_per_m == pytest.approx(0.154, abs=0.001)
        assert gap == pytest.approx(30.0, abs=1e-9)
        assert info.ref_inflection_x_m - info.trigger_x_m == pytest.approx(26.0, abs=1e-9)
    assert info.ref_amplitude_m == 3.5
    assert (info.lead_length_m, info.lead_width_m, info.lead_center_y_m) == (4.6, 1.8, 0.0)
    # trigger time + ~6 s of manoeuvre fit in the run
    assert info.duration_s >= sc.trigger_time_s + 6.0 - 1e-9


def test_scenario_ids_unique_and_sets_match_names():
    infos = {n: load_scenario(n).bus_info() for n in list_scenarios()}
    ids = [i.scenario_id for i in infos.values()]
    assert len(set(ids)) == len(ids) and all(0 <= i <= 255 for i in ids)
    for name, info in infos.items():
        expected = (0 if name in ("nominal", "track") else 5 if name == "prebrake" else 7 if name.startswith("paperfit_")
                    else int(name[3]))
        assert info.set_id == expected, name


def test_paper_set_values():
    assert [load_scenario(f"set1_v{v:03d}").speed_set_mps * 3.6 for v in (75, 100)] == pytest.approx([75, 100])
    assert load_scenario("set2_mu05").mu == 0.5 and load_scenario("set2_mu05").speed_set_mps * 3.6 == pytest.approx(80)
    assert load_scenario("set3_w70").wind_speed_mps * 3.6 == pytest.approx(70)
    assert load_scenario("set4_c2_05").c2_mps2 == 0.5


def test_nominal_matches_set1_90kph_except_identity():
    a, b = load_scenario("nominal").bus_info(), load_scenario("set1_v090").bus_info()
    assert vars(a) | {"scenario_id": 0, "set_id": 0} == vars(b) | {"scenario_id": 0, "set_id": 0}


def test_prebrake_geometry():
    sc = load_scenario("prebrake")
    info = sc.bus_info()
    v0, a = info.speed_set_mps, info.prebrake_decel_mps2
    assert a == pytest.approx(0.4 * 9.81, rel=1e-3)
    assert info.prebrake_start_x_m == pytest.approx(v0 * sc.lead_in_s)
    # braking 2 s at the demand from prebrake_start_x ends exactly at the trigger
    assert info.trigger_x_m - info.prebrake_start_x_m == pytest.approx(v0 * 2.0 - 0.5 * a * 4.0)
    assert load_scenario("nominal").bus_info().prebrake_decel_mps2 == 0.0


def _one_line(exc):
    msg = str(exc.value)
    assert "\n" not in msg and len(msg) < 200
    return msg


def test_unknown_name_is_one_line_error():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("foo")
    msg = _one_line(exc)
    assert "'foo'" in msg and "plant scenarios" in msg


@pytest.mark.parametrize("edit, words", [
    (lambda t: t.replace("mu = 0.90", ""), ("missing", "mu")),
    (lambda t: t.replace("mu = 0.90", 'mu = "high"'), ("mu", "number")),
    (lambda t: t.replace("mu = 0.90", "mu = 3.0"), ("mu", "range")),
    (lambda t: t.replace("scenario_id = 0", "scenario_id = 300"), ("scenario_id", "range")),
    (lambda t: t.replace("scenario_id = 0", "scenario_id = 1.5"), ("scenario_id", "integer")),
    (lambda t: t + "\nspeeed_kph = 3\n", ("unknown", "speeed_kph")),
    (lambda t: t.replace('ref_slope = "nominal"', 'ref_slope = "steep"'), ("ref_slope",)),
    (lambda t: t.replace("duration_s = 7.0", "duration_s = 0.5"), ("duration_s", "trigger")),
    (lambda t: t + "\n[[[", ("TOML",)),
])
def test_bad_file_gives_one_line_error(tmp_path, edit, words):
    src = (SCENARIO_DIR / "nominal.toml").read_text()
    bad = edit(src)
    assert bad != src
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = _one_line(exc)
    for w in words:
        assert w in msg


def test_copied_file_loads_by_path(tmp_path):
    path = tmp_path / "my_run.toml"
    shutil.copy(SCENARIO_DIR / "set2_mu05.toml", path)
    sc = load_scenario(str(path))
    assert sc.name == "my_run" and sc.mu == 0.5
    with pytest.raises(ScenarioError):
        load_scenario(tmp_path / "missing.toml")
