"""Brake hydraulics (paper eq. (27)-(28)) and the steering actuator: dead time, lag, rate limits, caps."""

import math

import numpy as np
import pytest

from dbc.limits import ROAD_WHEEL_ANGLE_MAX_RAD, ROAD_WHEEL_RATE_MAX_RADPS


def _brake_trace(sim, cmd, seconds):
    sim.set_command(0.0, cmd)
    out = []
    for _ in range(int(round(seconds / sim.dt_s))):
        sim.step()
        out.append((sim.time_s, *sim.brake_torque_nm))
    return np.array(out)


def test_brake_dead_time_per_axle(make_sim):
    tr = _brake_trace(make_sim(), (1000.0, 1000.0, 500.0, 500.0), 0.2)
    t, fl, rl = tr[:, 0], tr[:, 1], tr[:, 3]
    first_fl = t[np.argmax(fl > 0)]
    first_rl = t[np.argmax(rl > 0)]
    # nothing before the dead time (front 60 ms, rear 20 ms), motion within one step after it
    assert first_fl == pytest.approx(0.060, abs=0.0015)
    assert first_rl == pytest.approx(0.020, abs=0.0015)


def test_brake_large_step_is_rate_limited_and_capped(make_sim, params):
    # a step to 10 kN m: pressure cap 160 bar -> 4900 / 1610 N m; slopes at Gamma * gain
    tr = _brake_trace(make_sim(), (10000.0, 10000.0, 10000.0, 10000.0), 1.5)
    t = tr[:, 0]
    dt = t[1] - t[0]
    for col, gamma, gain, tmax in ((1, params.pressure_rate_max_front_barps, params.torque_gain_front_nmpbar, 4900.0),
                                   (3, params.pressure_rate_max_rear_barps, params.torque_gain_rear_nmpbar, 1610.0)):
        tb = tr[:, col]
        slope = np.diff(tb) / dt
        assert slope.max() <= gamma * gain * (1 + 1e-9)
        # the rate limit is what is seen first: the lag alone would start at 160 bar / T_l
        assert slope.max() == pytest.approx(gamma * gain, rel=1e-6)
        assert tb.max() <= tmax + 1e-6
        assert tb[-1] == pytest.approx(tmax, rel=0.01)


def test_brake_small_step_shows_first_order_lag(make_sim, params):
    # 100 N m front = 3.3 bar: 3.3 bar / 0.12 s = 27 bar/s << 230 bar/s, so no rate limit; the
    # response reaches 63 % one lag time constant after the dead time
    tr = _brake_trace(make_sim(), (100.0, 0.0, 50.0, 0.0), 0.6)
    t = tr[:, 0]
    for col, td, tl, final in ((1, params.dead_time_front_s, params.lag_front_s, 100.0),
                               (3, params.dead_time_rear_s, params.lag_rear_s, 50.0)):
        tb = tr[:, col]
        t63 = t[np.argmax(tb >= 0.632 * final)]
        assert t63 == pytest.approx(td + tl, abs=0.003)
    assert tr[-1, 2] == 0.0 and tr[-1, 4] == 0.0      # the other wheels stay unbraked


def test_brake_release_and_negative_commands(make_sim):
    sim = make_sim()
    _brake_trace(sim, (2000.0, 2000.0, 800.0, 800.0), 1.0)
    tr = _brake_trace(sim, (-50.0, -50.0, -50.0, -50.0), 1.0)   # negative = no braking
    assert (tr[:, 1:] >= 0).all()
    assert tr[-1, 1:].max() < 5.0      # rate-limited release then the lag tail (e^-5 of 2 kN m)


def _steer_trace(sim, cmd, seconds):
    sim.set_command(cmd, (0, 0, 0, 0))
    out = []
    for _ in range(int(round(seconds / sim.dt_s))):
        sim.step()
        out.append((sim.time_s, sim.road_wheel_angle_rad, sim.road_wheel_rate_radps))
    return np.array(out)


def test_steering_small_step_second_order(make_sim, params):
    # 0.01 rad needs a peak rate of ~0.01 * 0.6 * wn ~ 0.4 rad/s < 0.93: unconstrained 2nd order,
    # zeta 0.7 -> ~4.6 % overshoot, 10-90 % rise ~ 1.6 / wn... we allow the usual bands
    tr = _steer_trace(make_sim(), 0.01, 0.5)
    t, a = tr[:, 0], tr[:, 1]
    assert a[-1] == pytest.approx(0.01, rel=1e-3)
    overshoot = a.max() / 0.01 - 1.0
    assert 0.02 < overshoot < 0.08
    wn = 2 * math.pi * params.natural_frequency_hz
    t10, t90 = t[np.argmax(a >= 0.001)], t[np.argmax(a >= 0.009)]
    assert (t90 - t10) == pytest.approx(2.2 / wn, rel=0.35)    # zeta 0.7 rise ~2.1-2.2 / wn
    assert np.abs(tr[:, 2]).max() < ROAD_WHEEL_RATE_MAX_RADPS


def test_steering_large_step_rate_and_angle_limits(make_sim):
    tr = _steer_trace(make_sim(), 1.0, 0.8)              # far beyond the angle limit
    a, rate = tr[:, 1], tr[:, 2]
    assert np.abs(rate).max() == pytest.approx(ROAD_WHEEL_RATE_MAX_RADPS, rel=1e-9)
    assert a.max() <= ROAD_WHEEL_ANGLE_MAX_RAD + 1e-12
    assert a[-1] == pytest.approx(ROAD_WHEEL_ANGLE_MAX_RAD, rel=1e-6)
    slope = np.diff(a) / (tr[1, 0] - tr[0, 0])
    assert slope.max() <= ROAD_WHEEL_RATE_MAX_RADPS * (1 + 1e-9)
    # the applied command is clipped to the limit too (truth column steer_cmd_rad)
    assert make_sim().truth_row()["steer_cmd_rad"] == 0.0
    sim = make_sim()
    sim.set_command(-5.0, (0, 0, 0, 0))
    assert sim.truth_row()["steer_cmd_rad"] == -ROAD_WHEEL_ANGLE_MAX_RAD


def test_bad_commands_rejected(make_sim):
    sim = make_sim()
    with pytest.raises(ValueError):
        sim.set_command(float("nan"), (0, 0, 0, 0))
    with pytest.raises(ValueError):
        sim.set_command(0.0, (0, 0, 0))
    with pytest.raises(ValueError):
        sim.set_command(0.0, (0, float("inf"), 0, 0))
