"""Speed controller vs brakes (yield, anti-windup, power cap), ABS option, standstill hold:
each against a hand calculation from sedan.toml."""

import dataclasses

import pytest

from dbc.limits import GRAVITY_MPS2
from plant.scenario import load_scenario


def _decel(sim, cmd, settle_s=0.5, window_s=1.0):
    """Brake with `cmd` after 0.5 s at speed; mean deceleration over `window_s` after `settle_s`."""
    sim.advance(0.5)
    sim.set_command(0.0, cmd)
    sim.advance(settle_s)
    v0, t0 = sim.vx_mps, sim.time_s
    drive = []
    for _ in range(int(round(window_s / sim.dt_s))):
        sim.step()
        drive.append(sim.drive_torque_nm)
    return (v0 - sim.vx_mps) / (sim.time_s - t0), 0.5 * (v0 + sim.vx_mps), max(drive)


def test_light_braking_matches_hand_calculation(make_sim, params):
    """1000/1000/200/200 N m (no wheel near its limit): a = (sum T_b / r + F_roll + F_drag) / m_eff,
    m_eff = m + 4 J / r^2 (wheel inertia), drag at the window's mean speed; no drive torque at all."""
    p = params
    a, v_mean, drive_max = _decel(make_sim(), (1000.0, 1000.0, 200.0, 200.0))
    r = p.wheel_radius_m
    f_drag = 0.5 * p.air_density_kgpm3 * p.drag_coefficient * p.frontal_area_m2 * v_mean ** 2
    f_roll = p.rolling_resistance_coeff * p.mass_kg * GRAVITY_MPS2
    a_hand = (2400.0 / r + f_roll + f_drag) / (p.mass_kg + 4.0 * p.wheel_inertia_kgm2 / r ** 2)
    assert drive_max == 0.0
    assert a == pytest.approx(a_hand, rel=0.02)


def test_moderate_braking_same_with_and_without_speed_controller(make_sim, params):
    """The issue's case 1500/1500/450/450 N m: with the PI speed controller within 5 % of the same
    braking with the controller disabled (torque cap 0); before the fix it was 3.3 vs 8.9 m/s^2."""
    cmd = (1500.0, 1500.0, 450.0, 450.0)
    a_with, _, drive_with = _decel(make_sim(), cmd)
    no_pi = dataclasses.replace(params, drive_torque_max_nm=0.0)
    a_without, _, _ = _decel(make_sim(params_override=no_pi), cmd)
    assert drive_with == 0.0
    assert a_with == pytest.approx(a_without, rel=0.05)
    assert a_with > 7.0                                   # rears lock at 450 N m: ~7.8 m/s^2


def test_integrator_holds_while_braking_and_small_commands_do_not_yield(make_sim, params):
    sim = make_sim()
    sim.advance(1.0)
    integ = sim._speed_int
    sim.set_command(0.0, (800.0, 800.0, 200.0, 200.0))
    sim.advance(2.0)                                     # 2 s at ~ -5 m/s^2 below the set speed
    assert sim._speed_int == integ                       # anti-windup: held, not wound up
    assert sim.drive_torque_nm == 0.0
    sim.set_command(0.0, (params.drive_yield_brake_cmd_nm * 0.5,) * 4)
    sim.step()
    assert sim.drive_torque_nm > 0.0                     # below the threshold the PI drives again


def test_power_cap_limits_drive_torque(make_sim, params):
    """Set speed 30 m/s from 15 m/s: the PI saturates at min(T_max, P r / v)."""
    sim = make_sim(speed_mps=30.0)
    sim.vx_mps = 15.0
    sim.wheel_speed_radps = [15.0 / params.wheel_radius_m] * 4
    for _ in range(3000):
        v = sim.vx_mps                                   # the cap uses the speed at the step's start
        sim.step()
        cap = min(params.drive_torque_max_nm, params.drive_power_max_w * params.wheel_radius_m / max(v, 1.0))
        assert sim.drive_torque_nm <= cap * (1.0 + 1e-9)
    v = sim.vx_mps
    sim.step()
    assert sim.drive_torque_nm == pytest.approx(params.drive_power_max_w * params.wheel_radius_m / v, rel=0.01)


def test_standstill_is_held_exactly_and_released_by_the_drive(make_sim, params):
    """Full braking from 5 m/s: once stopped with the wheels locked the car stays exactly at rest
    (before: it rocked at -0.4..+0.55 m/s on the tyres' slip spring); releasing the brakes lets
    the speed controller pull away again."""
    sim = make_sim(speed_mps=5.0)
    sim.set_command(0.0, (4900.0, 4900.0, 1610.0, 1610.0))
    sim.advance(1.5)
    assert sim.held
    x_stop = sim.x_m
    v_max = 0.0
    for _ in range(3000):
        sim.step()
        v_max = max(v_max, abs(sim.vx_mps), abs(sim.vy_mps))
    assert v_max == 0.0 and sim.x_m == x_stop
    # hand check of the stopping distance: v^2 / (2 a) with a within [0.6, 1.05] mu g
    mu_g = sim.scenario.mu * GRAVITY_MPS2
    assert 25.0 / (2 * 1.05 * mu_g) < x_stop < 25.0 / (2 * 0.6 * mu_g) + 5.0 * 0.08
    sim.set_command(0.0, (0.0,) * 4)
    sim.advance(3.0)
    assert not sim.held and sim.vx_mps > 0.5


@pytest.mark.parametrize("mu", [0.5, 0.9])
def test_abs_keeps_wheels_rolling_and_stops_shorter(make_sim, mu):
    """Full brake command from 80 km/h. Without ABS the wheels lock; with it no wheel stays locked
    above the ABS cut-out speed, the ABS cycles, and the stop is shorter (peak vs sliding friction)."""
    out = {}
    for use_abs in (False, True):
        sim = make_sim(speed_mps=80 / 3.6, mu=mu, abs_enabled=use_abs)
        sim.set_command(0.0, (4900.0, 4900.0, 1610.0, 1610.0))
        locked_steps = 0
        while sim.vx_mps > 0.5 and sim.time_s < 10.0:
            sim.step()
            if sim.vx_mps > 3.0 and min(sim.wheel_speed_radps) == 0.0:
                locked_steps += 1
        out[use_abs] = (sim.x_m, locked_steps, sim.abs.release_count if sim.abs else None)
    x_off, locked_off, _ = out[False]
    x_on, locked_on, releases = out[True]
    assert locked_off > 100                              # > 0.1 s with a locked wheel
    assert locked_on < 30                                # only momentary locks (< 30 ms in all)
    assert min(releases) >= 2
    assert x_on < x_off
    v0 = 80 / 3.6
    assert x_on > v0 ** 2 / (2 * 1.05 * mu * GRAVITY_MPS2)   # never better than ~ the peak friction


def test_scenario_abs_key(tmp_path):
    from plant.scenario import SCENARIO_DIR, ScenarioError
    assert load_scenario("nominal").abs_enabled is False
    src = (SCENARIO_DIR / "nominal.toml").read_text()
    path = tmp_path / "abs_on.toml"
    path.write_text(src.replace("abs = false", "abs = true"))
    assert load_scenario(str(path)).abs_enabled is True
    path.write_text(src.replace("abs = false", "abs = 1"))
    with pytest.raises(ScenarioError, match="abs = 1 must be true or false"):
        load_scenario(str(path))
