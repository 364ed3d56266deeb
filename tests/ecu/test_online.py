"""x_0 and p from a snapshot (ecu.online): the generated C function the runtime calls agrees
with the numpy implementation it was generated from, over random snapshots, for every
controller, with and without a last issued brake command, inside and outside the
pre-braking window; and the numpy implementation is what the OCP expects (spot values)."""

import numpy as np
import pytest
from ecu_cases import scenario, state
from hypothesis import given, settings
from hypothesis import strategies as st_

from dbc import limits
from ecu import layout as L
from ecu import online
from ecu.controller import CONTROLLERS

finite = lambda lo, hi: st_.floats(lo, hi, allow_nan=False, allow_infinity=False)  # noqa: E731


@st_.composite
def snapshots(draw):
    vx = draw(finite(0.0, 45.0))
    st = state(vx=vx, vy=draw(finite(-3, 3)), r=draw(finite(-1, 1)), psi=draw(finite(-0.5, 0.5)),
               x=draw(finite(-20, 300)), y=draw(finite(-5, 5)), delta=draw(finite(-0.6, 0.6)),
               tb=tuple(draw(finite(-50, 6000)) for _ in range(4)), ax=draw(finite(-10, 5)), ay=draw(finite(-10, 10)),
               drive=draw(finite(0, 1500)),
               wheel_speed_radps=tuple(draw(finite(0.0, 160.0)) for _ in range(4)))
    sc = scenario(speed=draw(finite(15, 35)), mu=draw(finite(0.2, 1.0)), prebrake=draw(st_.sampled_from([0.0, 4.0])),
                  amplitude=draw(st_.sampled_from([3.5, -3.5])))
    issued = draw(st_.one_of(st_.none(), st_.tuples(*[finite(0, 5000)] * 4).map(np.array)))
    return st, sc, issued


@pytest.mark.parametrize("name", CONTROLLERS)
@settings(max_examples=60, deadline=None)
@given(case=snapshots())
def test_generated_online_function_equals_the_numpy_one(controllers, name, case):
    st, sc, issued = case
    ctrl = controllers[name]
    ctrl._issued_tb = None if issued is None else np.clip(issued, 0.0, limits.BRAKE_TORQUE_MAX_NM)
    x0_np, p_np = ctrl.online_data_numpy(st, sc)
    x0_c = ctrl._load_inputs(st, sc).copy()
    p_c = ctrl._c.p.copy()
    np.testing.assert_allclose(x0_c, x0_np, rtol=1e-12, atol=1e-12)
    ctrl._c.x0[:] = np.nan
    np.testing.assert_array_equal(ctrl._load_inputs(st, sc, ctrl._c.online_x0), x0_c)   # online_x0: the same x_0
    np.testing.assert_array_equal(ctrl._c.p, p_c)                                        # and p left alone
    np.testing.assert_allclose(p_c, p_np, rtol=1e-12, atol=1e-9)
    ctrl.reset()


def test_online_data_spot_values(controllers):
    ctrl = controllers["planar"]
    ctrl.reset()
    sc = scenario(prebrake=4.0)                          # window from x = 10 m to the trigger at 60 m
    x0, p = ctrl.online_data_numpy(state(vx=25.0, x=20.0, tb=(-5.0, 9000.0, 100.0, 0.0)), sc)
    assert x0[L.TB_ACT][0] == 0.0 and x0[L.TB_ACT][1] == limits.BRAKE_TORQUE_MAX_NM[1] / L.TORQUE_SCALE_NM   # clamped into the box
    np.testing.assert_array_equal(x0[L.TB_CAL], x0[L.TB_ACT])  # nothing issued yet: Tb_cal starts at the measured torque
    assert p[L.P_IBD] == 1.0                             # inside the pre-braking window
    xs = 20.0 + 25.0 * L.TS * np.arange(1, L.N + 1)
    inside = xs < sc.trigger_x_m
    assert np.all(p[L.P_VXW:L.P_VXW + L.N][inside] == ctrl._vx_weight)
    assert np.all(p[L.P_VXW:L.P_VXW + L.N][~inside] == 0.0)
    assert np.all(p[L.P_VXREF:L.P_VXREF + L.N][inside] < 25.0)
    # the constraints' mu: the announced one times the calibration's usable-friction fraction
    assert p[L.P_MU] == pytest.approx(sc.mu_nominal * ctrl.vehicle.friction_scale, rel=1e-12)
    if ctrl.vehicle.name == "identified":                # the default: the car reaches < mu g
        assert ctrl.vehicle.friction_scale < 1.0
    _, p_bike = controllers["lin-bicycle"].online_data_numpy(state(vx=25.0, x=20.0), sc)
    np.testing.assert_array_equal(p_bike[L.P_CALPHA:L.P_CALPHA + 4], [ctrl.vehicle.c_alpha_front_npr] * 2
                                  + [ctrl.vehicle.c_alpha_rear_npr] * 2)
    assert p_bike[L.P_IBD] == 0.0 and np.all(p_bike[L.P_VXW:L.P_VXW + L.N] == 0.0)


def test_measurement_vector_layout():
    st, sc = state(vx=21.0, tb=(1.0, 2.0, 3.0, 4.0)), scenario(mu=0.55)
    m = online.measurement(st, sc, np.array([5.0, 6.0, 7.0, 8.0]))
    f = online._fields(m)
    assert f.vx_mps == 21.0 and f.mu_nominal == 0.55 and f.issued_known == 1.0
    np.testing.assert_array_equal(f.brake_torque_nm, [1, 2, 3, 4])
    np.testing.assert_array_equal(f.issued_brake_torque_nm, [5, 6, 7, 8])
    np.testing.assert_array_equal(f.wheel_speed_radps, st.wheel_speed_radps)
    assert f.ref_inflection_x_m == sc.ref_inflection_x_m and f.drive_torque_nm == st.drive_torque_nm
    assert online.measurement(st, sc, None)[online.N_MEAS - 1] == 0.0
