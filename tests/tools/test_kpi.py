"""KPI functions on synthetic signals with known answers."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tools import kpi


def first_order(tau=0.5, dt=1e-4, t_end=5.0):
    t = np.arange(0.0, t_end, dt)
    return t, 1.0 - np.exp(-t / tau)


def second_order(zeta, wn, dt=1e-4, t_end=12.0):
    t = np.arange(0.0, t_end, dt)
    wd = wn * math.sqrt(1 - zeta ** 2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2) * np.sin(wd * t))
    return t, y


def test_first_order_step():
    tau = 0.5
    t, y = first_order(tau)
    k = kpi.step_response_kpis(t, y, y_final=1.0)
    assert k["overshoot_pct"] == 0.0
    assert k["rise_s"] == pytest.approx(tau * math.log(9.0), abs=1e-4)        # 10 % -> 90 %
    assert k["settling_s"] == pytest.approx(tau * math.log(50.0), abs=1e-4)   # into the 2 % band for good


def test_first_order_step_scaled_offset_and_negative():
    tau = 0.3
    t, y = first_order(tau)
    k = kpi.step_response_kpis(t + 7.0, 2.0 - 3.5 * y, y_final=-1.5)          # 2 -> -1.5, starts at t = 7
    assert k["overshoot_pct"] == 0.0
    assert k["rise_s"] == pytest.approx(tau * math.log(9.0), abs=1e-4)
    assert k["settling_s"] == pytest.approx(tau * math.log(50.0), abs=1e-4)   # measured from t[0]


@pytest.mark.parametrize("zeta", [0.2, 0.45, 0.7])
def test_second_order_step(zeta):
    wn = 4.0
    t, y = second_order(zeta, wn)
    k = kpi.step_response_kpis(t, y, y_final=1.0)
    assert k["overshoot_pct"] == pytest.approx(100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta ** 2)), rel=1e-3)
    assert k["peak_time_s"] == pytest.approx(math.pi / (wn * math.sqrt(1 - zeta ** 2)), abs=2e-4)
    ts = k["settling_s"]
    # the envelope bound: the response is inside the band once the envelope is
    assert ts <= -math.log(0.02 * math.sqrt(1 - zeta ** 2)) / (zeta * wn) + 1e-3
    after, before = t >= ts + 1e-3, (t > ts - 0.05) & (t < ts - 1e-3)
    assert np.all(np.abs(y[after] - 1) <= 0.02)
    assert np.any(np.abs(y[before] - 1) > 0.02)
    # rise time: the 10 % and 90 % crossings themselves
    i10, i90 = np.argmax(y >= 0.1), np.argmax(y >= 0.9)
    assert k["rise_s"] == pytest.approx(t[i90] - t[i10], abs=2e-4)


def test_step_never_settles_or_rises():
    t = np.linspace(0, 1, 101)
    y = 0.5 * t                                      # reaches only 50 % of the final value 1
    k = kpi.step_response_kpis(t, y, y_final=1.0)
    assert k["rise_s"] is None
    assert k["settling_s"] is None
    assert kpi.step_response_kpis(t, np.zeros_like(t), y_final=0.0)["overshoot_pct"] is None


def test_rms_and_nrmse():
    t = np.linspace(0, 2 * math.pi, 100001)
    assert kpi.rms(np.sin(t)) == pytest.approx(1 / math.sqrt(2), rel=1e-4)
    assert kpi.rms(np.full(10, -3.0)) == 3.0
    ref = np.array([0.0, 1.0, 2.0, 4.0])
    assert kpi.nrmse_pct(ref + 0.2, ref) == pytest.approx(5.0)                # 0.2 / 4 * 100
    assert math.isnan(kpi.nrmse_pct([1.0], [0.0]))


def test_wrap_angle():
    assert kpi.wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert kpi.wrap_angle(-0.1) == pytest.approx(-0.1)


LEAD = dict(lead_rear_x=50.0, lead_center_y=0.0, lead_length=4.6, lead_width=1.8)


def test_dtc_straight_offset_pass():
    # SV drives straight at y = 2.5 past the lead: right side at 2.5 - 0.9, lead's left at 0.9 -> DTC 0.7
    x = np.arange(0.0, 80.0, 0.25)
    r = kpi.distance_to_collision(x, np.full_like(x, 2.5), np.zeros_like(x), **LEAD)
    assert not r["collision"]
    assert r["dtc_m"] == pytest.approx(0.7, abs=1e-9)


def test_dtc_yawed_corner():
    # constant heading 0.1 rad along a straight line; at the pass the right-front corner is at
    # y_cg + 1.95 sin(0.1) - 0.9 cos(0.1)
    yaw = 0.1
    x = np.arange(0.0, 60.0, 0.05)
    y = 1.5 + (x - 45.0) * math.tan(yaw)
    r = kpi.distance_to_collision(x, y, np.full_like(x, yaw), **LEAD)
    # right-front corner at lead_rear_x: solve x_cg + 1.95 cos + 0.9 sin = 50
    x_cg = 50.0 - 1.95 * math.cos(yaw) - 0.9 * math.sin(yaw)
    y_cg = 1.5 + (x_cg - 45.0) * math.tan(yaw)
    expected = y_cg + 1.95 * math.sin(yaw) - 0.9 * math.cos(yaw) - 0.9
    assert not r["collision"]
    assert r["dtc_raw_m"] == pytest.approx(expected, abs=1e-6)
    assert r["dtc_m"] == r["dtc_raw_m"] > 0.15
    # the same line 1.2 m further right: the right-rear corner later cuts the lead's left-rear corner
    r = kpi.distance_to_collision(x, y - 1.2, np.full_like(x, yaw), **LEAD)
    assert r["collision"] and r["dtc_m"] == 0.0


def test_dtc_collision_head_on_and_corner_clip():
    x = np.arange(0.0, 80.0, 0.25)
    r = kpi.distance_to_collision(x, np.zeros_like(x), np.zeros_like(x), **LEAD)
    assert r["collision"] and r["dtc_m"] == 0.0
    # the right-front corner clears the lead's rear, but the SV swings back into the lead's side
    y = np.where(x < 52.0, 2.0, 1.6)
    r = kpi.distance_to_collision(x, y, np.zeros_like(x), **LEAD)
    assert r["dtc_raw_m"] == pytest.approx(0.2, abs=1e-9)
    assert r["collision"] and r["dtc_m"] == 0.0
    # just touching is not a collision; 1 cm of overlap is
    assert not kpi.distance_to_collision(x, np.full_like(x, 1.8), np.zeros_like(x), **LEAD)["collision"]
    assert kpi.distance_to_collision(x, np.full_like(x, 1.79), np.zeros_like(x), **LEAD)["collision"]


def test_dtc_sv_never_reaches_lead():
    x = np.arange(0.0, 30.0, 0.25)
    r = kpi.distance_to_collision(x, np.zeros_like(x), np.zeros_like(x), **LEAD)
    assert r["dtc_m"] is None and not r["collision"] and not r["passed"]


def test_rectangles_overlap_rotated():
    a = kpi.footprint_corners(0.0, 0.0, math.pi / 4, kpi.Footprint(1.0, 1.0, 2.0))
    b = kpi.lead_corners(1.3, 0.0, 1.0, 1.0)      # the diamond's tip reaches x = 1.414
    c = kpi.lead_corners(1.5, 0.0, 1.0, 1.0)
    assert kpi.rectangles_overlap(a, b)
    assert not kpi.rectangles_overlap(a, c)


@settings(max_examples=40, deadline=None)
@given(dx=st.floats(-8, 8), dy=st.floats(-4, 4), yaw=st.floats(-math.pi, math.pi))
def test_overlap_is_symmetric_and_matches_sampling(dx, dy, yaw):
    a = kpi.footprint_corners(dx, dy, yaw)
    b = kpi.lead_corners(0.0, 0.0, 4.6, 1.8)
    assert bool(kpi.rectangles_overlap(a, b)) == bool(kpi.rectangles_overlap(b, a))
    # points sampled inside a that lie inside b imply an overlap
    u = np.linspace(0.02, 0.98, 15)
    p = a[0] + (a[1] - a[0]) * u[:, None, None] + (a[3] - a[0]) * u[None, :, None]
    inside_b = (p[..., 0] > 0) & (p[..., 0] < 4.6) & (np.abs(p[..., 1]) < 0.9)
    if inside_b.any():
        assert kpi.rectangles_overlap(a, b)


def test_gg_and_kamm():
    u = kpi.gg_utilisation([0.0, 3.0, 9.0], [0.0, 4.0, 0.0], 1.0, g=10.0)
    assert np.allclose(u, [0.0, 0.5, 0.9])
    k = kpi.kamm_utilisation([300.0, 0.0, 10.0], [400.0, 0.0, 0.0], [1000.0, 0.0, 0.0], 0.5)
    assert k[0] == pytest.approx(1.0) and k[1] == 0.0 and math.isinf(k[2])
    s = kpi.utilisation_summary(k)
    assert s["samples_over"] == 1 and s["samples"] == 3


def test_sideslip_and_rate():
    t = np.linspace(0, 1, 101)
    vy = 0.5 * t
    beta = kpi.sideslip(np.full_like(t, 25.0), vy)
    assert beta[-1] == pytest.approx(math.atan(0.5 / 25.0))
    assert np.allclose(kpi.rate(t, 2 * t), 2.0)


def test_wheel_lock_counts_runs_beyond_the_slip_limit():
    """Hand-made wheel speeds at vx 20 m/s, r 0.31 m: fl locked 0.10 s (one event), fr dips to
    slip 0.6 for 0.03 s only (< 50 ms: none), rl rolls, rr locked twice for 0.2 s; below 2 m/s
    a stopped wheel is no lock."""
    from tools.kpi import wheel_lock
    t = np.arange(0.0, 1.0, 0.001)
    vx = np.full(t.size, 20.0)
    vx[900:] = 1.0
    roll = vx / 0.31
    w = np.stack([roll] * 4, axis=1)
    w[100:200, 0] = 0.0
    w[300:330, 1] = 0.4 * roll[300:330]
    w[400:600, 3] = 0.0
    w[700:900, 3] = 0.1 * roll[700:900]
    w[900:, :] = 0.0
    out = wheel_lock(t, vx, w)
    assert out["events"] == [1, 0, 0, 2]
    assert out["locked_s"][0] == pytest.approx(0.1, abs=1e-9)
    assert out["locked_s"][3] == pytest.approx(0.4, abs=1e-9)
    assert out["total_events"] == 3
    assert out["slip_max"][1] == pytest.approx(0.6)


def test_brake_after_settling_hand_made():
    """Four wheels at 10 ms from 0 to 2 s, settled at 1.0 s: fl decays 200 e^(-(t-0.9)/0.1) from
    0.9 s (so 200 e^-1 = 73.6 N m at 1.0 s, the peak after settling), fr 0, rl a step to 30 N m at
    1.5 s, rr 10 N m throughout: at the end |(fl + rl) - (fr + rr)| = 200 e^-11 + 30 - 10."""
    from tools.kpi import brake_after
    t = np.round(np.arange(0.0, 2.001, 0.01), 6)
    fl = np.where(t >= 0.9, 200.0 * np.exp(-(t - 0.9) / 0.1), 0.0)
    tb = np.stack([fl, np.zeros(t.size), np.where(t >= 1.5, 30.0, 0.0), np.full(t.size, 10.0)], axis=1)
    out = brake_after(t, tb, 1.0)
    assert out["peak_nm"] == pytest.approx(200.0 * math.exp(-1.0))
    assert out["peak_wheel"] == 0 and out["peak_after_s"] == pytest.approx(0.0, abs=1e-9)
    assert out["end_nm"] == pytest.approx(30.0)
    assert out["differential_end_nm"] == pytest.approx(200.0 * math.exp(-11.0) + 20.0)
    assert out["differential_peak_nm"] == pytest.approx(200.0 * math.exp(-1.0) - 10.0)
    assert out["samples"] == 101
    # later on, only rl's step and rr remain
    assert brake_after(t, tb, 1.6)["peak_nm"] == pytest.approx(30.0)
    # never settled, or settled after the last sample: nothing to report
    assert brake_after(t, tb, None)["peak_nm"] is None
    assert brake_after(t, tb, 2.5)["peak_nm"] is None
