"""hil identify: the fits recover known parameters from synthetic data (hand-set truth), the
calibration text carries them, and the named calibrations resolve."""

import math

import numpy as np
import pytest

from ecu import calibration
from tools import identify


@pytest.fixture(scope="module")
def veh():
    return calibration.load_vehicle(calibration.CALIBRATIONS["paper"])


def _log(delta, v, dt=0.005):
    t = np.arange(delta.size) * dt
    return {"t": t, "delta": delta, "vx": np.full(t.size, v)}


def test_bicycle_fit_recovers_known_stiffnesses(veh):
    """Data made by the linear bicycle itself with C_f 90, C_r 80 kN/rad: the fit returns them."""
    truth = (90e3, 80e3, veh.yaw_inertia_kgm2)
    logs = {}
    for v in (17.0, 25.0, 33.0):
        t = np.arange(0, 8, 0.005)
        d = np.where(t > 1.0, math.radians(0.5), 0.0) + math.radians(0.3) * np.sin(2 * np.pi * (0.2 * t + 0.1 * t * t))
        log = _log(d, v)
        log["r"], log["ay"] = identify.bicycle_response(truth, log, veh)
        logs[f"run_{v}"] = log
    fit = identify.fit_bicycle(logs, veh, list(logs))
    assert fit["cf_axle_npr"] == pytest.approx(90e3, rel=1e-4)
    assert fit["cr_axle_npr"] == pytest.approx(80e3, rel=1e-4)
    assert fit["residual_rms"] < 1e-4


def test_model_yaw_gain_is_the_textbook_formula(veh):
    """r/delta = v / (L + K v^2): neutral steer (lf C_f = lr C_r) gives v / L."""
    L = veh.lf_m + veh.lr_m
    cf = 100e3
    cr = cf * veh.lf_m / veh.lr_m
    assert identify.model_yaw_gain(cf, cr, veh, 25.0) == pytest.approx(25.0 / L)
    assert identify.model_yaw_gain(120e3, 140e3, veh, 25.0) < 25.0 / L     # understeer


def test_brake_lag_fit_recovers_dead_time_and_lag():
    t = np.arange(0, 2, 0.005)
    cmd = np.where(t >= 0.5, 300.0, 0.0)
    tau = np.maximum(t - 0.5 - 0.06, 0.0)
    log = {"t": t, "tb": 300.0 * (1 - np.exp(-tau / 0.12)), "cmd": cmd}
    fit = identify.fit_brake_lag(log, "tb", "cmd")
    assert fit["dead_time_s"] == pytest.approx(0.06, abs=2e-3)
    assert fit["lag_s"] == pytest.approx(0.12, rel=0.02)


def test_identified_calibration_is_the_default_and_paper_stays():
    assert calibration.calibration_file("identified").name == "vehicle.toml"
    assert calibration.calibration_file("paper").name == "vehicle_paper.toml"
    default = calibration.load_vehicle(calibration.calibration_file())
    paper = calibration.load_vehicle(calibration.CALIBRATIONS["paper"])
    assert default.name == "identified" and paper.name == "paper"
    assert paper.friction_scale == 1.0 and 0.5 < default.friction_scale < 1.0
    assert default.c_alpha_front_npr != paper.c_alpha_front_npr
    with pytest.raises(calibration.CalibrationError, match="not a calibration name"):
        calibration.calibration_file("nonsense")


def test_identify_on_the_plant_meets_the_yaw_gain_and_friction_bounds():
    """The real run on the plant: the identified model's steady yaw gain within 10 % of the car's
    at every speed; usable friction fractions in (0.8, 1.05]; residuals reported per run."""
    res = identify.identify(progress=False)["result"]
    for g in res["yaw_gain"]:
        assert abs(g["identified_err_pct"]) < 10.0
    assert 0.8 < res["friction_usable_lateral"] <= 1.05
    assert 0.8 < res["friction_usable_longitudinal"] <= 1.05
    assert set(res["bicycle"]["per_run"]) == {f"{k}_{s:.0f}" for k in ("step", "sweep") for s in identify.SPEEDS_KPH}


def test_bad_calibration_name_is_a_one_line_usage_error(tmp_path):
    import os
    import subprocess
    import sys
    env = dict(os.environ, HIL_ECU_CALIBRATION="nonsense")
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "campaign", "--scenarios", "nominal", "-o", str(tmp_path)],
                          env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "HIL_ECU_CALIBRATION='nonsense'" in proc.stderr
