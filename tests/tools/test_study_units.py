"""Units of the Dask campaign tools that need no processes: spec hashing, the Parquet table,
the Monte Carlo draws, the Wilson interval, the limit bisection, spec errors."""

import tomllib

import pandas as pd
import pytest

from plant.params import load_vehicle_params
from plant.scenario import load_scenario
from tools import limits, montecarlo, sweep
from tools.runspec import make_spec, materialise, spec_hash
from tools.study import SpecError, wilson_interval
from tools.table import ResultsTable


def test_spec_hash_is_stable_and_changes_with_anything_that_shapes_the_run():
    a = make_spec("set1_v100", "planar")
    assert spec_hash(a) == spec_hash(make_spec("set1_v100", "planar"))
    others = [make_spec("set1_v100", "lin-bicycle"), make_spec("set1_v100", "planar", {"mu": 0.5}),
              make_spec("set1_v100", "planar", params_overrides={"mass_kg": 1500.0}),
              make_spec("set1_v100", "planar", calibration="paper"), make_spec("set1_v100", "planar", seed=3)]
    assert len({spec_hash(s) for s in [a, *others]}) == 6


def test_a_change_of_the_controllers_weights_changes_the_hash_so_a_resume_runs_again(monkeypatch):
    """The resume key covers the solver's identity (its build-cache key: OCP sources, calibration,
    weights): a campaign resumed after a retune does not reuse the old rows."""
    import ecu.codegen
    a = make_spec("set1_v100", "planar")
    monkeypatch.setattr(ecu.codegen, "cache_key", lambda controller: "retuned")
    b = make_spec("set1_v100", "planar")
    assert b["solver"] == "retuned" != a["solver"] and spec_hash(a) != spec_hash(b)


def test_materialised_files_load_with_the_plants_own_loaders(tmp_path):
    spec = make_spec("set2_mu05", "planar", {"wind_kph": 20.0}, {"mass_kg": 1550.0, "lf_m": 1.10})
    scenario_path, params_path = materialise(spec, tmp_path)
    sc = load_scenario(scenario_path)
    assert sc.name == "set2_mu05" and sc.mu == 0.5 and sc.wind_speed_mps == pytest.approx(20.0 / 3.6)
    p = load_vehicle_params(params_path)
    assert p.mass_kg == 1550.0 and p.lf_m == 1.10 and p.lr_m == load_vehicle_params().lr_m
    with pytest.raises(ValueError, match="unknown plant parameter"):
        make_spec("nominal", "planar", params_overrides={"mass": 1.0})


def test_table_rows_survive_a_reload_and_only_ok_runs_count_as_done(tmp_path):
    ok, bad = make_spec("nominal", "planar"), make_spec("nominal", "lin-bicycle")
    table = ResultsTable(tmp_path / "results.parquet")
    table.add(ok, {"spec_hash": spec_hash(ok), "scenario": "nominal", "controller": "planar", "ok": True,
                   "dtc_m": 0.61, "collision": False, "error": None})
    table.add(bad, {"spec_hash": spec_hash(bad), "scenario": "nominal", "controller": "lin-bicycle", "ok": False,
                    "error": "plant run: refused", "dtc_m": None})
    table.flush()
    frame = pd.read_parquet(tmp_path / "results.parquet")
    assert len(frame) == 2 and set(frame["controller"]) == {"planar", "lin-bicycle"}
    assert frame.loc[frame.ok, "sc_mu"].item() == 0.9
    again = ResultsTable(tmp_path / "results.parquet")
    assert again.done(spec_hash(ok))["dtc_m"] == 0.61
    assert again.done(spec_hash(bad)) is None


def test_wilson_interval_matches_the_textbook_values():
    assert wilson_interval(0, 200) == pytest.approx((0.0, 0.01884), abs=1e-4)      # rule of three-ish
    lo, hi = wilson_interval(10, 100)
    assert (lo, hi) == pytest.approx((0.05523, 0.17437), abs=1e-4)
    assert wilson_interval(100, 100)[1] == 1.0


def _mc_spec(tmp_path):
    path = tmp_path / "mc.toml"
    path.write_text('base = "nominal"\ncontrollers = ["planar"]\n[uncertain]\n'
                    'mass_kg = { dist = "normal", mean = 1.0, sd = 0.05 }\n'
                    'cg_shift_m = { dist = "uniform", low = -0.1, high = 0.1 }\n'
                    'friction_scale = { dist = "uniform", low = 0.8, high = 1.0 }\n'
                    'wind_kph = { dist = "uniform", low = 0.0, high = 30.0, mode = "add" }\n')
    return montecarlo.load_spec(path, montecarlo.KNOWN)


def test_monte_carlo_draws_reproduce_from_the_seed_and_map_onto_files(tmp_path):
    spec = _mc_spec(tmp_path)
    a = montecarlo.build_specs(spec, 5, seed=7, name="mc.toml")
    b = montecarlo.build_specs(spec, 8, seed=7, name="mc.toml")
    c = montecarlo.build_specs(spec, 5, seed=8, name="mc.toml")
    assert [spec_hash(s) for s in a] == [spec_hash(s) for s in b[:5]]     # same seed: same runs, prefix-stable
    assert not {spec_hash(s) for s in a} & {spec_hash(s) for s in c}
    base = load_vehicle_params()
    s = a[0]
    f = s["sample"]["friction_scale"]
    assert s["params"]["mu_ref_y"] == pytest.approx(base.mu_ref_y / f)      # road mu = told mu x f
    assert s["params"]["lf_m"] + s["params"]["lr_m"] == pytest.approx(base.wheelbase_m)
    assert s["scenario"]["mu"] == 0.9 and 0.0 <= s["scenario"]["wind_kph"] <= 30.0


def test_monte_carlo_and_sweep_specs_give_one_line_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[uncertain]\nmass_kg = { dist = "gamma", k = 2 }\n')
    with pytest.raises(SpecError, match="normal"):
        montecarlo.build_specs(montecarlo.load_spec(bad, montecarlo.KNOWN), 1, 0, "bad.toml")
    grid = tmp_path / "grid.toml"
    grid.write_text('base = "nominal"\n[grid]\nspeed = [80, 90]\n')
    with pytest.raises(SpecError, match="not a scenario key"):
        sweep.build_specs(sweep.load_spec(grid, sweep.KNOWN), "grid.toml")
    grid.write_text('base = "nominal"\n[grid]\nmu = [0.5, 2.0]\n')
    with pytest.raises(SpecError, match="out of range"):
        sweep.build_specs(sweep.load_spec(grid, sweep.KNOWN), "grid.toml")


def test_sweep_is_the_product_of_its_grid(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('base = "nominal"\ncontrollers = ["planar", "lin-bicycle"]\n[fixed]\nref_slope = "from_c2"\n'
                    '[grid]\nspeed_kph = [80.0, 100.0]\nc2 = [6.0, 8.0, 10.0]\n')
    specs, grid = sweep.build_specs(sweep.load_spec(path, sweep.KNOWN), "s.toml")
    assert len(specs) == 2 * 3 * 2 and len({spec_hash(s) for s in specs}) == 12
    assert {s["scenario"]["name"] for s in specs} >= {"nominal_v80_c2_6", "nominal_v100_c2_10"}
    assert all(s["scenario"]["ref_slope"] == "from_c2" for s in specs)


def test_bisection_brackets_the_limit_within_the_tolerance():
    for true_gap in (22.4, 33.3, 59.0):
        b = limits.Bisection(20.98, 60.0)
        while b.result is None:
            for gap in b.next_gaps():
                b.feed(gap, gap >= true_gap)
        found, censored = b.result
        assert not censored and true_gap <= found <= true_gap + limits.GAP_TOL_M
    b = limits.Bisection(20.98, 60.0)
    for gap in b.next_gaps():
        b.feed(gap, True)
    assert b.result == (20.98, True)           # avoids even at the smallest gap the bus carries


def test_limit_runs_scale_the_reference_with_the_gap(tmp_path):
    for gap in (limits.smallest_gap_m(), 30.0, 45.0):
        spec = limits.cell_spec("planar", 100.0, 0.7, gap)
        sc = load_scenario(materialise(spec, tmp_path / f"g{gap}")[0])
        assert sc.trigger_gap_m == pytest.approx(gap, rel=1e-5)
        # x_c and 1/k scale with the gap exactly as the gap itself (the from_c2 geometry)
        assert sc.ref_inflection_after_trigger_m / sc.trigger_gap_m == pytest.approx(26.0 / 30.0)
        assert sc.c2_mps2 <= 10.23 + 1e-9
        assert tomllib.loads(next((tmp_path / f"g{gap}").glob("lim_*.toml")).read_text())["ref_slope"] == "from_c2"
