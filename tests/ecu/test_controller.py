"""Properties of the generated NMPC solvers (openpilot's MPC property tests, adapted):
agreement with a converged CasADi reference, constraint satisfaction, null reference ->
null plan, mirror symmetry, refusal of non-finite inputs, no CasADi at run time."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from ecu_cases import scenario, state

from dbc import limits
from ecu import layout as L
from ecu.controller import CONTROLLERS, Controller, check_finite

MID_MANOEUVRE = dict(vx=24.8, vy=0.15, r=0.12, psi=0.05, x=84.0, y=1.2, delta=0.02,
                     tb=(300.0, 40.0, 120.0, 10.0), ay=2.5)


def _mirror_state(st):
    tb = st.brake_torque_nm
    ws = st.wheel_speed_radps
    return dataclasses.replace(st, vy_mps=-st.vy_mps, yaw_rate_radps=-st.yaw_rate_radps, yaw_rad=-st.yaw_rad,
                               y_m=-st.y_m, road_wheel_angle_rad=-st.road_wheel_angle_rad,
                               brake_torque_nm=(tb[1], tb[0], tb[3], tb[2]),
                               wheel_speed_radps=(ws[1], ws[0], ws[3], ws[2]), ay_mps2=-st.ay_mps2)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_zero_reference_straight_gives_zero_plan(controllers, name):
    ctrl = controllers[name]
    ctrl.reset()
    for _ in range(3):
        res = ctrl.solve(state(), scenario(amplitude=0.0))
        assert res.ok, res.status
    assert np.max(np.abs(res.plan_x[:, L.DELTA])) < 1e-6    # steering
    assert np.max(np.abs(res.plan_x[:, L.Y])) < 1e-6        # lateral position
    angle, tb = ctrl.command()
    assert abs(angle) < 1e-6
    if ctrl.layout.has_brakes:
        # "~0" at solver accuracy: HPIPM stops at a complementarity of ~1e-4 (torques in
        # kN m) with the Tb_cal >= 0 multiplier ~0.01 (the linear brake cost), which leaves
        # the torque ~1e-2 kN m above its bound: tens of N m out of 4900 at the far end of
        # the horizon (less than 1 %), and what is commanded now stays well below that
        assert np.max(np.abs(res.plan_x[:, L.TB])) < 50.0   # N m, whole horizon
    assert max(tb) < 20.0                                     # N m: < 0.05 m/s^2 of deceleration


@pytest.mark.parametrize("name", CONTROLLERS)
def test_mirrored_lane_change_gives_mirrored_plan(controllers, name):
    ctrl = controllers[name]
    st = state(**MID_MANOEUVRE)
    ctrl.reset()
    a = ctrl.solve(st, scenario(amplitude=3.5))
    ctrl.reset()
    b = ctrl.solve(_mirror_state(st), scenario(amplitude=-3.5))
    assert a.ok and b.ok
    odd = [L.VY, L.R, L.PSI, L.Y, L.DELTA]                    # flip sign
    np.testing.assert_allclose(b.plan_x[:, odd], -a.plan_x[:, odd], atol=1e-6)
    np.testing.assert_allclose(b.plan_x[:, L.VX], a.plan_x[:, L.VX], atol=1e-6)
    if ctrl.layout.has_brakes:
        act, cal = L.TB_ACT.start, L.TB_CAL.start
        swap = [act + 1, act, act + 3, act + 2, cal + 1, cal, cal + 3, cal + 2]   # fl<->fr, rl<->rr (act and cal)
        np.testing.assert_allclose(b.plan_x[:, L.TB], a.plan_x[:, swap], atol=1e-3)
        assert np.max(a.plan_x[:, L.TB]) > 10.0               # the case really brakes
    assert np.max(np.abs(a.plan_x[:, L.DELTA])) > 1e-3


@pytest.mark.parametrize("field,value,match", [
    ("vx_mps", float("nan"), r"state\.vx_mps"),
    ("wheel_speed_radps", (80.0, 80.0, float("inf"), 80.0), r"state\.wheel_speed_radps\[2\]"),
    ("brake_torque_nm", (0.0, float("nan"), 0.0, 0.0), r"state\.brake_torque_nm\[1\]"),
    ("drive_torque_nm", float("-inf"), r"state\.drive_torque_nm"),
])
def test_non_finite_state_is_refused(controllers, field, value, match):
    ctrl = controllers["planar"]
    with pytest.raises(ValueError, match=match):
        ctrl.solve(dataclasses.replace(state(), **{field: value}), scenario())


@pytest.mark.parametrize("field", ["ref_slope_per_m", "mu_nominal", "prebrake_decel_mps2"])
def test_non_finite_scenario_is_refused(controllers, field):
    with pytest.raises(ValueError, match=rf"scenario\.{field}"):
        controllers["nl-bicycle"].solve(state(), dataclasses.replace(scenario(), **{field: float("nan")}))


def test_check_finite_accepts_finite():
    check_finite(state(), "state")


def _reference_solution(ctrl):
    """IPOPT on the same NLP (same parameters, same bounds, x_0 pinned)."""
    from ecu.ocp import reference_solver
    solver, _ = reference_solver(ctrl.name)
    c = ctrl._c
    sol = solver(x0=c.w0, p=c.p, lbx=c.lbx, ubx=c.ubx, lbg=c.lbg, ubg=c.ubg)
    assert solver.stats()["success"], solver.stats()["return_status"]
    return np.array(sol["x"]).ravel()


@pytest.mark.parametrize("name", CONTROLLERS)
def test_generated_solver_converges_to_reference(controllers, name):
    """Repeated RTI iterations at a fixed problem converge to the NLP's KKT point, which
    IPOPT finds to 1e-10. Tolerance: HPIPM stops each QP at an absolute residual of
    hpipm_tol (1e-4), so the RTI fixed point is a KKT point only to about that level; the
    plan's sensitivity to such a residual is ~1e-3 in SI units (checked below on y in m,
    delta in rad and brake torques in kN m)."""
    pytest.importorskip("casadi")
    ctrl = controllers[name]
    ctrl.reset()
    res = ctrl.solve(state(**MID_MANOEUVRE), scenario())
    assert res.ok
    for _ in range(3):
        res = ctrl.iterate_in_place(10)
        assert res.ok, res.status
    w_ref = _reference_solution(ctrl)
    X_ref, U_ref = ctrl.layout.split(w_ref)
    X, _ = ctrl.layout.split(ctrl._c.x.copy())
    np.testing.assert_allclose(X[:, L.Y], X_ref[:, L.Y], atol=2e-3)     # y [m]
    np.testing.assert_allclose(X[:, L.DELTA], X_ref[:, L.DELTA], atol=1e-3)     # delta [rad]
    np.testing.assert_allclose(X[:, L.R], X_ref[:, L.R], atol=2e-3)     # r [rad/s]
    if ctrl.layout.has_brakes:
        np.testing.assert_allclose(X[:, L.TB_CAL], X_ref[:, L.TB_CAL], atol=0.03)  # Tb_cal [kN m]


@pytest.mark.parametrize("name", CONTROLLERS)
@pytest.mark.parametrize("case", ["nominal", "low_mu"])
def test_plan_satisfies_constraints(controllers, name, case):
    pytest.importorskip("casadi")
    from ecu.ocp import build_nlp
    ctrl = controllers[name]
    lay = ctrl.layout
    sc = scenario(mu=0.9 if case == "nominal" else 0.35)
    ctrl.reset()
    res = None
    for _ in range(4):
        res = ctrl.solve(state(**MID_MANOEUVRE), sc)
        assert res.ok, res.status
    if case == "low_mu":
        # saturated case: one RTI step is a Newton step from the last linearisation, so
        # check the converged plan (the closed loop re-linearises every 35 ms)
        res = ctrl.iterate_in_place(15)
        assert res.ok, res.status
    w = ctrl._c.x.copy()
    X, U = lay.split(w)
    tol = 1e-6
    xl, xu = lay.state_bounds()
    ul, uu = lay.control_bounds()
    assert np.all(X[1:] >= xl - tol) and np.all(X[1:] <= xu + tol)
    assert np.all(U >= ul - tol) and np.all(U <= uu + tol)
    assert np.all(np.abs(res.plan_x[1:, L.DELTA]) <= limits.ROAD_WHEEL_ANGLE_MAX_RAD + tol)
    assert np.all(np.abs(res.plan_u[:, 0]) <= limits.ROAD_WHEEL_RATE_MAX_RADPS + tol)
    if lay.has_brakes:
        assert np.all(res.plan_x[:, L.TB_CAL] <= np.array(limits.BRAKE_TORQUE_MAX_NM) + 1e-3)
        assert np.all(res.plan_x[:, L.TB] >= -1e-3)
    # soft rows: violation only up to the reported slack (plus the RTI linearisation error,
    # the plan is one Newton step from the last linearisation)
    nlp = build_nlp(name)
    path = nlp["path"]
    for k in range(1, lay.N):
        rows = np.array(path(X[k], U[k], ctrl._c.p)).ravel()   # rows already include -s
        assert np.all(rows <= (0.05 if case == "nominal" else 2e-3)), (k, rows)
    assert np.all(res.plan_slack >= -tol)
    if case == "nominal":
        assert res.max_slack < 1e-3


def test_command_walks_along_the_last_plan(controllers):
    ctrl = controllers["planar"]
    ctrl.reset()
    assert not ctrl.has_plan
    with pytest.raises(RuntimeError):
        ctrl.command()
    res = ctrl.solve(state(**MID_MANOEUVRE), scenario())
    assert ctrl.has_plan and res.ok
    for j in (1, 2, 7, L.N, L.N + 5):
        angle, tb = ctrl.command(steps_ahead=j)
        k = min(j, L.N)
        assert angle == pytest.approx(res.plan_x[k, L.DELTA])
        np.testing.assert_allclose(tb, np.clip(res.plan_x[k, L.TB_CAL], 0, None), atol=1e-9)
    # the issued torques become the Tb_cal memory of the next solve
    ctrl.command(1)
    x0 = ctrl.measured_x0(state(**MID_MANOEUVRE))
    np.testing.assert_allclose(x0[L.TB_CAL] * L.TORQUE_SCALE_NM, np.clip(res.plan_x[1, L.TB_CAL], 0, None), atol=1e-9)
    ctrl.reset()
    x0 = ctrl.measured_x0(state(**MID_MANOEUVRE))
    np.testing.assert_allclose(x0[L.TB_CAL] * L.TORQUE_SCALE_NM, MID_MANOEUVRE["tb"])


def test_bicycle_commands_no_brakes(controllers):
    ctrl = controllers["nl-bicycle"]
    ctrl.reset()
    ctrl.solve(state(**MID_MANOEUVRE), scenario())
    assert ctrl.command()[1] == (0.0, 0.0, 0.0, 0.0)


def test_pre_braking_tracks_speed_ramp_with_ibd(controllers):
    ctrl = controllers["planar"]
    ctrl.reset()
    sc = scenario(amplitude=3.5, prebrake=4.0)
    st = state(x=20.0)
    p = ctrl.parameters(st, sc)
    assert p[L.P_IBD] == 1.0 and np.all(p[L.P_VXW:L.P_VXW + L.N] > 0)
    for _ in range(3):
        res = ctrl.solve(st, sc)
        assert res.ok
    tb = res.plan_x[:, L.TB_CAL]
    assert tb[1:].sum() > 100.0                                  # it brakes
    front, rear = tb[5:, :2].sum(axis=1), tb[5:, 2:].sum(axis=1)
    assert np.all(front >= rear)                                 # IBD keeps the rear below the front
    assert controllers["nl-bicycle"].parameters(st, sc)[L.P_VXW:L.P_VXW + L.N].max() == 0.0


def test_runtime_does_not_import_casadi(controllers):
    code = ("import sys; from ecu.controller import Controller; "
            "c = Controller.load('lin-bicycle', build_if_missing=False); "
            "assert 'casadi' not in sys.modules, 'casadi imported'; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr


def test_two_controllers_of_one_kind_in_one_process(controllers):
    other = Controller.load("lin-bicycle", build_if_missing=False)
    res = other.solve(state(), scenario())
    assert res.ok
