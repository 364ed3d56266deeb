"""Report writer on a hand-made results list, including a failed run."""

import json

from tools import paper
from tools.report import placement, write_report


def _info(set_id, v_kmh=90.0, mu=0.9, wind_kmh=0.0, c2=5.0):
    return {"scenario_id": 1, "set_id": set_id, "speed_set_mps": v_kmh / 3.6, "mu_nominal": mu,
            "wind_speed_mps": wind_kmh / 3.6, "c2_mps2": c2}


def _run(name, controller, info, dtc=0.4, mp=1.0, collision=False, **extra):
    run = {"set": str(info["set_id"]), "scenario": info, "scenario_name": name, "controller": controller,
           "collision": collision, "dtc_m": 0.0 if collision else dtc, "overshoot_pct": mp, "settling_s": 3.0,
           "rise_s": 1.1, "y_nrmse_pct": 3.0, "psi_nrmse_pct": 10.0, "r_nrmse_pct": 20.0, "d_off_m": 0.01,
           "ay_max_mps2": 5.5, "beta_max_deg": 1.2, "deadline_misses": 0, "solve_ms_p50": 1.1, "solve_ms_p99": 1.6,
           "solve_ms_max": 2.0, "cycles": 300, "ok": True}
    run.update(extra)
    return run


def results():
    runs = []
    for v in paper.SET1_SPEEDS_KMH:
        runs.append(_run(f"set1_v{v:03d}", "planar", _info(1, v_kmh=v), dtc=0.9 - 0.005 * v, mp=0.5))
        runs.append(_run(f"set1_v{v:03d}", "nl-bicycle", _info(1, v_kmh=v), dtc=0.5 - 0.004 * v, mp=3.0,
                         collision=v == 100))
        runs.append(_run(f"set1_v{v:03d}", "lin-bicycle", _info(1, v_kmh=v), dtc=0.52 - 0.004 * v, mp=30.0,
                         collision=v == 100))
    for mu in paper.SET2_MUS:
        runs.append(_run(f"set2_mu{int(mu * 10):02d}", "planar", _info(2, v_kmh=80, mu=mu), dtc=0.5 * mu))
    for w in paper.SET3_WINDS_KMH:
        runs.append(_run(f"set3_w{w:02d}", "planar", _info(3, wind_kmh=w), dtc=0.41 - 0.003 * w))
    for c2 in paper.SET4_C2:
        runs.append(_run(f"set4_c2_{int(c2 * 10):02d}", "planar", _info(4, c2=c2)))
    # a failed run: no scenario info at all, only the name
    runs.append({"set": "2", "scenario": "set2_mu05", "controller": "lin-bicycle", "ok": False,
                 "error": "ECU process exited with code 1 | see ecu.log", "collision": None, "dtc_m": None,
                 "overshoot_pct": None, "deadline_misses": None, "solve_ms_p99": None})
    runs.append({"set": "prebrake", "scenario": "prebrake", "controller": "planar", "ok": True, "collision": False,
                 "dtc_m": 0.8, "overshoot_pct": 0.2, "deadline_misses": 0, "solve_ms_p99": float("nan")})
    return runs


def test_placement_from_info_and_from_name():
    assert placement({"scenario": _info(3, wind_kmh=30)})["wind_kmh"] == 30.0
    assert placement({"scenario": "set2_mu05"})["mu"] == 0.5
    assert placement({"scenario": "set2_mu10"})["mu"] == 1.0
    assert placement({"scenario": "set4_c2_05"})["c2"] == 0.5
    assert placement({"scenario": "set1_v075"})["speed_kmh"] == 75.0
    assert placement({"scenario": "prebrake"})["set"] == "prebrake"


def test_write_report(tmp_path):
    path = write_report(results(), tmp_path)
    text = path.read_text()
    assert path == tmp_path / "report.md"
    for heading in ("Table 6", "Table 7", "Fig. 8", "Fig. 9", "KPI definitions", "Why our numbers may differ",
                    "Failed runs", "Solve time per run"):
        assert heading in text
    assert "failed" in text and "ECU process exited with code 1" in text
    # Table 6 row at 0 km/h: ours 0.41 beside the paper's 0.41, difference +0.00
    assert "0.41 / 0.41 (+0.00)" in text
    # the 100 km/h benchmark collisions are reported and the claim is checked
    assert "(collision)" in text
    assert "| holds |" in text
    for png in ("fig8_dtc_m.png", "fig8_overshoot_pct.png", "fig9_dtc_m.png", "solve_times.png"):
        assert (tmp_path / png).is_file(), png
        assert f"]({png})" in text
    data = json.loads((tmp_path / "results.json").read_text())
    assert len(data["runs"]) == len(results())
    failed = [r for r in data["runs"] if not r["ok"]]
    assert len(failed) == 1 and failed[0]["error"]
    assert data["runs"][-1]["solve_ms_p99"] is None       # NaN is written as null


def test_report_with_only_failed_runs(tmp_path):
    runs = [{"scenario": "nominal", "controller": "planar", "ok": False, "error": "plant crashed"}]
    text = write_report(runs, tmp_path).read_text()
    assert "plant crashed" in text
    assert json.loads((tmp_path / "results.json").read_text())["runs"][0]["ok"] is False
