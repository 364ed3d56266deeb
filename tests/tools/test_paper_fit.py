"""paper-fit scenario files: the fitted geometry lands on the bus as intended (hand check)."""

import pytest

from dbc.reference import logistic_slope_for_c2
from plant.scenario import load_scenario
from tools.paper_fit import family, scenario_text


def test_nominal_candidate_has_the_fitted_k_gap_and_x_c(tmp_path):
    path = tmp_path / "cand.toml"
    path.write_text(scenario_text(1.6, 28.0, description="t", sid=80))
    sc = load_scenario(str(path))
    assert sc.c2_mps2 == pytest.approx(8.0)
    assert sc.ref_slope_per_m == pytest.approx(logistic_slope_for_c2(8.0, 25.0, 3.5))
    assert sc.trigger_gap_m == pytest.approx(30.0, rel=1e-5)
    assert sc.ref_inflection_after_trigger_m == pytest.approx(28.0, rel=1e-5)


def test_family_scales_c2_and_keeps_the_paper_set_values(tmp_path):
    fam = family(2.0, 30.0)
    assert len(fam) == 24
    for stem, text in fam.items():
        (tmp_path / f"{stem}.toml").write_text(text)
    s4 = load_scenario(str(tmp_path / "paperfit_s4_c2_05.toml"))
    assert s4.c2_mps2 == pytest.approx(1.0)                       # paper C2 0.5 x 2
    # a gentler lane change starts proportionally earlier (Set 4's rule): gap x k constant
    nom = load_scenario(str(tmp_path / "paperfit_nominal.toml"))
    assert s4.trigger_gap_m * s4.ref_slope_per_m == pytest.approx(nom.trigger_gap_m * nom.ref_slope_per_m)
    assert s4.duration_s >= s4.trigger_time_s + s4.trigger_gap_m / s4.speed_set_mps + 5.0
    w70 = load_scenario(str(tmp_path / "paperfit_s3_w70.toml"))
    assert w70.wind_speed_mps == pytest.approx(70 / 3.6)
    assert load_scenario(str(tmp_path / "paperfit_s2_mu05.toml")).mu == 0.5


def test_rms_normalisations_of_a_trace_match_a_hand_calculation(tmp_path, synth):
    # the campaign report's RMS-normalisation lines (tools.paper_fit.rms_normalisations) stopped with a
    # TypeError once; here on the synthetic trace (tests/tools/synth_trace.py), checked by hand
    import numpy as np
    import synth_trace as synth_mod

    from dbc.reference import lane_change_reference
    from tools.paper_fit import rms_normalisations
    path = synth_mod.write_log(tmp_path / "run.log", synth.messages, candump_style=True)
    out = rms_normalisations(path)
    assert len(out) == 7 and all(len(v) == 3 and all(np.isfinite(v)) for v in out.values())
    info = synth.info
    y_ref, _, _ = lane_change_reference(synth.x, synth_mod.SPEED, info.ref_amplitude_m, info.ref_slope_per_m,
                                        info.ref_inflection_x_m)
    w = synth.x >= info.trigger_x_m
    e = (synth.y - y_ref)[w]
    ours = np.sqrt(np.mean(e ** 2)) / np.max(np.abs(y_ref[w])) * 100.0
    assert out["RMS / max abs(ref) (ours)"][0] == pytest.approx(ours, rel=0.02)   # signal quantisation on the bus
