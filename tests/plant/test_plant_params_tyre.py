"""Vehicle parameter file and the Magic Formula tyre: loading, derived values, tyre properties."""

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.limits import BRAKE_TORQUE_MAX_FRONT_NM, BRAKE_TORQUE_MAX_REAR_NM, GRAVITY_MPS2
from plant.params import DEFAULT_PARAMS_PATH, ParamsError, VehicleParams, load_vehicle_params
from plant.tyre import make_magic_formula


def test_default_sedan_values(params):
    assert isinstance(params, VehicleParams)
    assert (params.mass_kg, params.yaw_inertia_kgm2, params.lf_m, params.lr_m) == (1400, 2400, 1.05, 1.65)
    assert params.wheelbase_m == pytest.approx(2.70)
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.mass_kg = 1.0
    # brake gains reproduce the paper's torque caps (13)-(14) at P_max (docs/scenarios.md §5)
    assert params.brake_torque_max_front_nm == pytest.approx(BRAKE_TORQUE_MAX_FRONT_NM)
    assert params.brake_torque_max_rear_nm == pytest.approx(BRAKE_TORQUE_MAX_REAR_NM)
    # static loads sum to the weight
    total = 2 * (params.static_wheel_load_front_n + params.static_wheel_load_rear_n)
    assert total == pytest.approx(params.mass_kg * GRAVITY_MPS2)


def test_expected_understeer_gradient_is_mild(params):
    # the design target (sedan.toml, LKY rear): ~1.6 deg/g, inside the 1-4 deg/g of production sedans
    k_deg_per_g = math.degrees(params.understeer_gradient_rad_per_mps2 * GRAVITY_MPS2)
    assert 1.0 < k_deg_per_g < 4.0


def test_bad_params_file(tmp_path):
    text = DEFAULT_PARAMS_PATH.read_text()
    p = tmp_path / "v.toml"
    p.write_text(text.replace("mass_kg = 1400.0", ""))
    with pytest.raises(ParamsError, match="missing key.*mass_kg"):
        load_vehicle_params(p)
    p.write_text(text.replace("mass_kg = 1400.0", 'mass_kg = "heavy"'))
    with pytest.raises(ParamsError, match="mass_kg"):
        load_vehicle_params(p)
    p.write_text(text.replace("mass_kg = 1400.0", "mass_kg = -1.0"))
    with pytest.raises(ParamsError, match="mass_kg must be > 0"):
        load_vehicle_params(p)
    p.write_text(text + "\n[extra]\nfoo = 1\n")
    with pytest.raises(ParamsError, match="unknown key.*foo"):
        load_vehicle_params(p)


@pytest.fixture(scope="module")
def tyre(params):
    return make_magic_formula(params)


def _scales(params, mu):
    return mu / params.mu_ref_x, mu / params.mu_ref_y


@pytest.mark.parametrize("mu", [0.5, 0.9, 1.0])
def test_pure_slip_peak_equals_road_mu_at_nominal_load(params, tyre, mu):
    # by construction (lambda_mu = mu / mu_ref) the peak at FNOMIN is mu * Fz in both directions
    fz = params.fz_nominal_n
    lx, ly = _scales(params, mu)
    peak_x = max(abs(tyre(-k / 1000, 0.0, fz, lx, ly, 1.0)[0]) for k in range(1, 1000))
    peak_y = max(abs(tyre(0.0, math.tan(math.radians(a / 20)), fz, lx, ly, 1.0)[1]) for a in range(1, 600))
    assert peak_x == pytest.approx(mu * fz, rel=2e-3)
    assert peak_y == pytest.approx(mu * fz, rel=2e-3)
    # locked wheel (kappa = -1) slides at a plausible fraction of the peak (passenger tyres ~0.6-0.85)
    assert 0.55 < abs(tyre(-1.0, 0.0, fz, lx, ly, 1.0)[0]) / peak_x < 0.9


def test_small_slip_slopes_match_stiffness(params, tyre):
    fz = params.static_wheel_load_front_n
    lx, ly = _scales(params, 0.9)
    eps = 1e-5
    ky = tyre(0.0, eps, fz, lx, ly, 1.0)[1] / eps
    assert ky == pytest.approx(params.cornering_stiffness_n_per_rad(fz, "front"), rel=1e-3)
    kx = tyre(eps, 0.0, fz, lx, ly, 1.0)[0] / eps
    dfz = (fz - params.fz_nominal_n) / params.fz_nominal_n
    expected = fz * (params.pkx1 + params.pkx2 * dfz) * math.exp(params.pkx3 * dfz)
    assert kx == pytest.approx(expected, rel=1e-3)
    # braking stiffness per unit load ~20 (Table A3.1 PKX1 21.5): sanity of the transcription
    assert 15 < kx / fz < 30


def test_load_dependence_is_degressive(params, tyre):
    # cornering stiffness per unit load and friction coefficient fall with load
    lx, ly = _scales(params, 0.9)
    ky = [tyre(0.0, 1e-5, fz, lx, ly, 1.0)[1] / 1e-5 / fz for fz in (2000, 4000, 6000)]
    assert ky[0] > ky[1] > ky[2]
    mu_y = [max(tyre(0.0, math.tan(math.radians(a / 10)), fz, lx, ly, 1.0)[1] for a in range(1, 300)) / fz
            for fz in (2000, 4000, 6000)]
    assert mu_y[0] > mu_y[1] > mu_y[2]


def test_combined_slip_reduces_both_forces(params, tyre):
    fz = 4000.0
    lx, ly = _scales(params, 0.9)
    ta = math.tan(math.radians(4.0))
    fy_pure = tyre(0.0, ta, fz, lx, ly, 1.0)[1]
    fx_pure = tyre(-0.1, 0.0, fz, lx, ly, 1.0)[0]
    fx_c, fy_c = tyre(-0.1, ta, fz, lx, ly, 1.0)
    # at 4 deg and kappa -0.1 (about the longitudinal peak) Table A3.1's weighting functions take
    # ~18 % off Fy and ~16 % off Fx; the resultant stays near the friction circle (MF does not
    # enforce a circle exactly: a few per cent above is normal for this set)
    assert 0 < fy_c < 0.9 * fy_pure
    assert 0 > fx_c > 0.9 * fx_pure
    assert math.hypot(fx_c, fy_c) < 1.1 * 0.9 * fz
    # locked wheel keeps very little side force
    assert abs(tyre(-1.0, ta, fz, lx, ly, 1.0)[1]) < 0.25 * fy_pure


@settings(max_examples=300, deadline=None)
@given(kappa=st.floats(-50, 50), ta=st.floats(-20, 20), fz=st.floats(0, 15000), mu=st.floats(0.1, 1.2))
def test_forces_finite_odd_and_inside_friction_ellipse(params, tyre, kappa, ta, fz, mu):
    lx, ly = _scales(params, mu)
    fx, fy = tyre(kappa, ta, fz, lx, ly, 1.3)
    assert math.isfinite(fx) and math.isfinite(fy)
    # mirror symmetry (asymmetry terms deliberately left out)
    fxm, fym = tyre(-kappa, -ta, fz, lx, ly, 1.3)
    assert fxm == pytest.approx(-fx, abs=1e-6) and fym == pytest.approx(-fy, abs=1e-6)
    # never more than the peak friction available at this load (small margin for rounding)
    dfz = (fz - params.fz_nominal_n) / params.fz_nominal_n
    mux = (params.pdx1 + params.pdx2 * dfz) * lx
    muy = -(params.pdy1 + params.pdy2 * dfz) * ly
    assert abs(fx) <= mux * fz * (1 + 1e-9) + 1e-9
    assert abs(fy) <= muy * fz * (1 + 1e-9) + 1e-9
