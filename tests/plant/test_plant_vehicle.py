"""Vehicle-model validation: cornering, linear-range yaw response, braking, robustness, energy."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import expm

from dbc.limits import GRAVITY_MPS2
from plant.bench import command_at

G = GRAVITY_MPS2


def _finite(sim):
    return all(math.isfinite(v) for v in sim.truth_values())


@pytest.mark.parametrize("speed", [15.0, 20.0, 25.0, 30.0])
def test_steady_state_understeer_gradient(make_sim, params, speed):
    """Constant steer, speed held by the PI: K_us = (delta - L r / vx) / a_y.

    Production sedans: 1-4 deg/g. At a_y ~ 2 m/s^2 the tyres are near linear, so K_us should be
    within 20 % of the value from the static axle stiffnesses (params.understeer_gradient...);
    load transfer with the front-biased roll stiffness may only add understeer, not remove it.
    """
    delta = 2.0 * params.wheelbase_m / speed ** 2 + 0.0035 * 2.0   # ~2 m/s^2 lateral
    sim = make_sim(speed_mps=speed)
    sim.set_command(delta, (0, 0, 0, 0))
    sim.advance(6.0)
    vx, r, ay = sim.vx_mps, sim.yaw_rate_radps, sim.ay_mps2
    assert vx == pytest.approx(speed, abs=0.1)          # speed controller holds the speed
    assert 1.0 < ay < 3.5
    k_us = (delta - params.wheelbase_m * r / vx) / ay
    k_deg_g = math.degrees(k_us * G)
    assert 1.0 < k_deg_g < 4.0
    expected = params.understeer_gradient_rad_per_mps2
    assert 0.95 * expected < k_us < 1.2 * expected


def test_understeer_grows_towards_the_limit(make_sim, params):
    """Degressive load sensitivity + front roll-stiffness bias: more understeer at higher a_y."""
    def k_at(delta):
        sim = make_sim(speed_mps=25.0)
        sim.set_command(delta, (0, 0, 0, 0))
        sim.advance(5.0)
        return (delta - params.wheelbase_m * sim.yaw_rate_radps / sim.vx_mps) / sim.ay_mps2, sim.ay_mps2
    k_lo, ay_lo = k_at(0.01)
    k_hi, ay_hi = k_at(0.04)
    assert ay_hi > 4.5 and k_hi > 1.15 * k_lo


def _bicycle_yaw_rate(params, speed, delta, t):
    cf, cr = params.axle_cornering_stiffness_n_per_rad()
    m, iz, a, b = params.mass_kg, params.yaw_inertia_kgm2, params.lf_m, params.lr_m
    A = np.array([[-(cf + cr) / (m * speed), -(a * cf - b * cr) / (m * speed) - speed],
                  [-(a * cf - b * cr) / (iz * speed), -(a * a * cf + b * b * cr) / (iz * speed)]])
    B = np.array([cf / m, a * cf / iz]) * delta
    # exact zero-order-hold discretisation at the sample spacing (t is uniform from dt)
    dt = t[1] - t[0]
    ad = expm(A * dt)
    bd = np.linalg.solve(A, (ad - np.eye(2)) @ B)
    x = np.zeros(2)
    out = []
    for _ in t:
        x = ad @ x + bd
        out.append(x[1])
    return np.array(out)


@pytest.mark.parametrize("speed", [15.0, 25.0])
def test_small_steer_step_matches_linear_bicycle(make_sim, params, speed):
    """0.005 rad step (a_y < 1 m/s^2): steady yaw-rate gain within 15 % of the linear bicycle with
    the same mass, inertia and static axle stiffnesses; the plant may lag it by the steering
    actuator (~25 ms) and tyre relaxation (sigma/v ~ 20-30 ms) but not by more than 80 ms, and it
    must not lead it."""
    delta = 0.005
    t = np.arange(1, 2001) * 1e-3
    r_bic = _bicycle_yaw_rate(params, speed, delta, t)
    sim = make_sim(speed_mps=speed)
    sim.set_command(delta, (0, 0, 0, 0))
    r_sim = []
    for _ in t:
        sim.step()
        r_sim.append(sim.yaw_rate_radps)
    r_sim = np.array(r_sim)
    assert r_sim[-1] == pytest.approx(r_bic[-1], rel=0.15)
    t63_bic = t[np.argmax(r_bic >= 0.632 * r_bic[-1])]
    t63_sim = t[np.argmax(r_sim >= 0.632 * r_sim[-1])]
    assert 0.0 <= t63_sim - t63_bic <= 0.080
    assert r_sim.max() < 1.15 * r_sim[-1]     # well damped, as the bicycle (overshoot < 7 %)


@pytest.mark.parametrize("mu", [0.9, 0.5])
def test_straight_braking_reaches_about_mu_g_and_locks(make_sim, params, mu):
    """Full brake command from 80 km/h: the deceleration peaks at 0.8-1.05 mu g while the slips pass
    their optimum, the wheels then lock (omega = 0, kappa -> -1) and the car slides at the locked
    friction (~0.6-0.8 of peak for this tyre) to a stop without NaN or reversing wheels."""
    sim = make_sim(speed_mps=80 / 3.6, mu=mu)
    sim.set_command(0.0, (5000.0, 5000.0, 2000.0, 2000.0))
    peak = 0.0
    locked = False
    for _ in range(12000):
        sim.step()
        peak = max(peak, -sim.ax_mps2)
        assert min(sim.wheel_speed_radps) >= 0.0
        if all(w == 0.0 for w in sim.wheel_speed_radps) and sim.vx_mps > 5.0:
            locked = True
            assert min(sim.kappa) < -0.9
            assert 0.55 * mu * G < -sim.ax_mps2 < 0.85 * mu * G
        if sim.vx_mps < 0.2:
            break
    assert _finite(sim)
    assert 0.8 * mu * G <= peak <= 1.05 * mu * G
    assert locked
    assert sim.vx_mps < 0.2
    assert abs(sim.y_m) < 0.05 and abs(sim.yaw_rad) < 1e-3   # symmetric braking stays straight


def test_brake_to_standstill_with_steer_and_hold(make_sim):
    """Locked wheels, steering, down through 1 m/s to standstill and 6 s more: bounded and settles."""
    sim = make_sim(speed_mps=25.0)
    sim.set_command(0.05, (4900.0, 4900.0, 1610.0, 1610.0))
    vmax = 0.0
    for k in range(12000):
        sim.step()
        if k % 10 == 0:
            assert _finite(sim)
        if sim.time_s > 6.0:
            vmax = max(vmax, abs(sim.vx_mps), abs(sim.vy_mps))
    assert _finite(sim)
    assert vmax < 1.0
    assert math.hypot(sim.vx_mps, sim.vy_mps) < 0.02 and abs(sim.yaw_rate_radps) < 0.01


def test_wheel_spin_from_low_speed_on_low_mu(make_sim):
    """Full drive torque at 1 m/s on mu 0.5 spins the front wheels: slip rises, the acceleration is
    limited by friction (front axle only: < mu g * front load share) and nothing blows up."""
    sim = make_sim(speed_mps=25.0, mu=0.5)
    sim.vx_mps = 1.0
    sim.wheel_speed_radps[:] = [1.0 / sim.params.wheel_radius_m] * 4
    amax = 0.0
    for _ in range(2000):
        sim.step()
        amax = max(amax, sim.ax_mps2)
    assert _finite(sim)
    assert sim.drive_torque_nm == pytest.approx(sim.params.drive_torque_max_nm)
    assert min(sim.kappa[:2]) > 0.3                     # driven wheels spin
    assert abs(sim.kappa[2]) < 0.05                     # rear wheels roll
    assert 0.0 < amax < 0.5 * G * 0.7


@pytest.mark.parametrize("kph", [75, 85, 100])
def test_no_instability_over_the_speed_range(make_sim, kph):
    """The bench's combined steer + differential-brake sequence and a hard evasive steer at each
    speed: finite, speed within the physically possible band, yaw rate bounded by mu g / v."""
    v = kph / 3.6
    for hard in (False, True):
        sim = make_sim(speed_mps=v)
        for k in range(3000):
            if k % 35 == 0:
                steer, brakes = command_at(k * 1e-3)
                if hard:
                    steer = 0.08 if k < 800 else -0.08 if k < 1600 else 0.0
                sim.set_command(steer, brakes)
            sim.step()
            assert abs(sim.yaw_rate_radps) < 1.5 * 0.9 * G / sim.vx_mps + 0.3
        assert _finite(sim)
        assert 0.7 * v < sim.vx_mps < 1.01 * v


def test_coasting_loses_energy_monotonically(make_sim, params):
    """No drive, no brakes (speed controller disabled by a zero torque cap), with and without a
    steady steer: kinetic energy (body translation + yaw + wheel spin) never increases."""
    p0 = dataclasses.replace(params, drive_torque_max_nm=0.0)
    for steer in (0.0, 0.02):
        sim = make_sim(speed_mps=25.0, params_override=p0)
        sim.set_command(steer, (0, 0, 0, 0))

        def energy(sim=sim):
            return (0.5 * p0.mass_kg * (sim.vx_mps ** 2 + sim.vy_mps ** 2)
                    + 0.5 * p0.yaw_inertia_kgm2 * sim.yaw_rate_radps ** 2
                    + sum(0.5 * p0.wheel_inertia_kgm2 * w * w for w in sim.wheel_speed_radps))
        e_prev = energy()
        e0 = e_prev
        for _ in range(200):
            sim.advance(0.02)
            e = energy()
            assert e <= e_prev + 1e-6 * e0
            e_prev = e
        # drag + rolling resistance ~ 400 N at 25 m/s: 4 s loses a few per cent of the energy
        assert 0.85 * e0 < e < 0.99 * e0


def test_speed_controller_holds_and_prebrake_ramps(make_sim, params):
    from plant.scenario import load_scenario
    sim = make_sim()
    sim.advance(3.0)
    assert sim.vx_mps == pytest.approx(25.0, abs=0.01)
    sc = load_scenario("prebrake")
    sim = make_sim(scenario=sc)
    # (600+600+190+190) N m / 0.31 m ~ 5.1 kN ~ 0.4 g with drag: the ECU's job, played open loop
    brake = (600.0, 600.0, 190.0, 190.0)
    drive_during = []
    while sim.time_s < sc.trigger_time_s + 0.5:
        if sim.x_m >= sc.prebrake_start_x_m and sim.time_s < sc.trigger_time_s:
            sim.set_command(0.0, brake)
            drive_during.append(sim.drive_torque_nm)
        else:
            sim.set_command(0.0, (0, 0, 0, 0))
        sim.step()
    v_end = sc.speed_set_mps - sc.prebrake_decel_mps2 * sc.prebrake_duration_s
    assert sim.speed_set_mps == pytest.approx(v_end, abs=1e-6)
    # the controller does not fight the brakes: little drive torque while braking
    assert np.mean(drive_during[300:]) < 150.0     # cruise feed-forward alone is ~100 N m
    assert sim.vx_mps == pytest.approx(v_end, abs=2.0)


def test_cross_wind_pushes_south(make_sim, params):
    """docs/scenarios.md §4: at 90 km/h the 70 km/h cross-wind gives ~1.75 kN towards -y; with no
    steering the car drifts to -y and yaws to the right (force ahead of the CG)."""
    sim = make_sim(wind_mps=70 / 3.6)
    sim.advance(0.01)
    assert sim.wind_fy_n == pytest.approx(-1750.0, rel=0.03)
    assert sim.wind_mz_nm == pytest.approx(0.3 * sim.wind_fy_n)
    sim.advance(2.0)
    assert sim.y_m < -0.3 and sim.yaw_rad < 0.0
    calm = make_sim(wind_mps=0.0)
    calm.advance(2.0)
    assert calm.wind_fy_n == 0.0 and calm.y_m == 0.0


def test_step_size_convergence(make_sim):
    """dt = 1 ms against dt = 0.25 ms on an evasive open-loop steer with braking: the chosen step
    changes the end position (after ~70 m of curved path) by less than 10 cm and the peak yaw rate
    by < 1 %. Part of the difference is only the command timing (thresholds fall on different
    steps: 1 ms at 25 m/s is 2.5 cm)."""
    def run(dt):
        sim = make_sim(dt_s=dt)
        n = int(round(3.0 / dt))
        rmax = 0.0
        for k in range(n):
            t = k * dt
            sim.set_command(0.06 * math.sin(2 * math.pi * 0.7 * t) if t < 1.43 else 0.0,
                            (800.0, 0.0, 300.0, 0.0) if 0.3 < t < 1.0 else (0.0, 0.0, 0.0, 0.0))
            sim.step()
            rmax = max(rmax, abs(sim.yaw_rate_radps))
        return sim.x_m, sim.y_m, rmax
    x1, y1, r1 = run(1e-3)
    x2, y2, r2 = run(2.5e-4)
    assert math.hypot(x1 - x2, y1 - y2) < 0.10
    assert r1 == pytest.approx(r2, rel=0.01)
