"""Truth recorder CSV, the published measurement (noise off/on, seeded), and the bench entry point."""

import math

import pytest

from dbc.contract import VehicleState
from plant.bench import run_bench
from plant.truth import TruthRecorder, read_truth_csv
from plant.vehicle import TRUTH_COLUMNS


def test_truth_columns_cover_every_logged_quantity():
    cols = set(TRUTH_COLUMNS)
    for name in ("time_s", "x_m", "y_m", "vx_mps", "steer_cmd_rad", "brake_cmd_fl_nm", "wind_fy_n"):
        assert name in cols
    for w in ("fl", "fr", "rl", "rr"):
        for q in ("fx_{}_n", "fy_{}_n", "fz_{}_n", "kappa_{}", "alpha_{}_rad", "wheel_speed_{}_radps",
                  "brake_torque_{}_nm", "brake_pressure_{}_bar"):
            assert q.format(w) in cols
    assert len(cols) == len(TRUTH_COLUMNS)


def test_recorder_writes_every_step(tmp_path, make_sim):
    sim = make_sim()
    path = tmp_path / "truth.csv"
    rows = []
    with TruthRecorder(path, chunk_rows=64) as rec:      # small chunks: exercise chunk rollover
        sim.set_command(0.02, (300.0, 0.0, 100.0, 0.0))
        for k in range(250):
            sim.step()
            rec.append(sim)
            rows.append(sim.truth_row())
            if k == 100:
                rec.flush()
        rec.append(rows[-1])                              # a dict row works too
    cols, data = read_truth_csv(path)
    assert cols == TRUTH_COLUMNS
    assert data.shape == (251, len(TRUTH_COLUMNS))
    for i in (0, 63, 64, 100, 249):
        for j, c in enumerate(cols):
            assert data[i, j] == pytest.approx(rows[i][c], rel=1e-8, abs=1e-12)
    assert data[-1, 0] == data[-2, 0]
    # loads sum to the weight within the aerodynamic-free planar model (no lift): check a row
    fz = sum(data[200, cols.index(f"fz_{w}_n")] for w in ("fl", "fr", "rl", "rr"))
    assert fz == pytest.approx(1400 * 9.81, rel=1e-6)


def test_measurement_without_noise_is_the_truth(make_sim):
    sim = make_sim()
    sim.set_command(0.01, (200.0, 200.0, 0.0, 0.0))
    sim.advance(0.5)
    st = sim.measurement(42)
    assert isinstance(st, VehicleState)
    assert st.plant_step == 42 and sim.measurement().plant_step == sim.step_count == 500
    assert st.sim_time_s == pytest.approx(0.5)
    row = sim.truth_row()
    assert (st.vx_mps, st.yaw_rate_radps, st.y_m, st.road_wheel_angle_rad, st.ay_mps2) == (
        row["vx_mps"], row["yaw_rate_radps"], row["y_m"], row["road_wheel_angle_rad"], row["ay_mps2"])
    assert st.brake_torque_nm == tuple(row[f"brake_torque_{w}_nm"] for w in ("fl", "fr", "rl", "rr"))
    assert st.drive_torque_nm == row["drive_torque_nm"]


def test_noise_is_seeded_and_off_by_default(make_sim):
    def run(seed):
        sim = make_sim(seed=seed, noise=True)
        sim.advance(0.2)
        return sim, sim.measurement()
    (s1, m1), (_, m2), (_, m3) = run(7), run(7), run(8)
    assert m1 == m2                     # same seed, same noise and bias
    assert m1 != m3
    truth = s1.truth_row()
    assert m1.vx_mps != truth["vx_mps"]
    assert abs(m1.vx_mps - truth["vx_mps"]) < 6 * s1.params.noise_vx_mps
    assert abs(m1.yaw_rate_radps - truth["yaw_rate_radps"]) < 6 * s1.params.noise_yaw_rate_radps + s1.params.bias_yaw_rate_radps
    # the truth itself is not disturbed by noise
    clean = make_sim()
    clean.advance(0.2)
    assert clean.truth_row() == truth


def test_advance_and_time(make_sim):
    sim = make_sim()
    assert sim.advance(0.035) == 35
    assert sim.step_count == 35 and sim.time_s == pytest.approx(0.035)
    with pytest.raises(ValueError):
        make_sim(dt_s=0.005)              # below 500 Hz is refused


def test_bench_runs_and_reports():
    r = run_bench(seconds=0.5)
    for key in ("realtime_factor", "steps", "dt_s", "sim_time_s", "wall_time_s"):
        assert key in r
    assert r["steps"] == 500 and r["dt_s"] == 0.001 and r["final_state_finite"]
    # a loose floor for a loaded CI machine; the target (>= 20x) is measured with `plant bench`
    assert r["realtime_factor"] > 3.0
    assert math.isclose(r["realtime_factor"], r["sim_time_s"] / r["wall_time_s"])
