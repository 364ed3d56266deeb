"""paper-fit claims on hand-made results: the holds / does-not-hold rule."""

from tools.report_paper import claims, paper_fit_section


def _r(scn, ctrl, dtc, mp, ay=5.0, col=False, d_off=0.0, rise=1.0):
    return {"ok": True, "set": 7, "scenario": scn, "controller": ctrl, "dtc_m": 0.0 if col else dtc, "collision": col,
            "overshoot_pct": mp, "ay_max_mps2": ay, "d_off_m": d_off, "rise_s": rise}


def test_claims_judged_by_the_stated_rule():
    runs = [_r("paperfit_nominal", "planar", 0.41, 0.01, ay=5.6), _r("paperfit_nominal", "nl-bicycle", 0.30, 2.0),
            _r("paperfit_nominal", "lin-bicycle", 0.5, 10.0),
            _r("paperfit_s1_v100", "planar", 0.3, 0.0), _r("paperfit_s1_v100", "nl-bicycle", 0.0, 5.0, col=True),
            _r("paperfit_s1_v100", "lin-bicycle", 0.0, 9.0, col=True)]
    got = {c["claim"]: c["holds"] for c in claims(runs)}
    assert got["nominal NMPC DTC (fitted)"] is True
    assert got["nominal NMPC M_p (residual, not fitted)"] is False        # 0.01 vs 1.34 %
    assert got["nominal nonlinear-bicycle DTC"] is True                   # 0.30 within 25 % of 0.26
    assert got["nominal linear-MPC overshoot"] is False                   # 10 vs 33 %
    assert got["at 100 km/h both baselines collide, the NMPC does not"] is True
    # Sets 1-2: only v100 present, NMPC best there; the linear MPC's DTC is not above the nl one (0 = 0)
    assert got["NMPC highest DTC in every case of Sets 1 and 2"] is True
    assert got["linear MPC: slightly higher DTC than the nonlinear bicycle, much more overshoot"] is False
    text = "\n".join(paper_fit_section(runs))
    assert "| nominal linear-MPC overshoot | about 33 % | 10.0 % | does not hold |" in text


def test_no_paper_fit_runs_no_section():
    assert paper_fit_section([_r("x", "planar", 0.4, 0.0) | {"set": 1}]) == []
