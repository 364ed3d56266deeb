"""Plant speed benchmark: how much faster than real time the vehicle model steps on one core.

Runs a scenario (default nominal: 90 km/h, mu 0.9) with a FIXED open-loop command sequence
updated every ECU cycle (35 ms): a 0.5 Hz sinusoidal road-wheel angle of 0.03 rad plus
differential brake pulses, so tyres work in the combined-slip range and the brake channels
are active. Every step's truth row is appended to a TruthRecorder (in-memory chunks); the CSV
formatting at close is timed separately (csv_write_s) because a real-time plant defers it.

    plant bench [--scenario NAME] [--json]
"""

from __future__ import annotations

import math
import os
import tempfile
import time

from dbc.limits import ECU_CYCLE_S
from plant.params import load_vehicle_params
from plant.scenario import load_scenario
from plant.truth import TruthRecorder
from plant.vehicle import VehicleSim


def command_at(t_s: float) -> tuple[float, tuple[float, float, float, float]]:
    """The fixed benchmark command at time t_s: (road-wheel angle [rad], brake torques [N m])."""
    steer = 0.03 * math.sin(2.0 * math.pi * 0.5 * t_s)
    phase = t_s % 2.0
    if 0.5 <= phase < 0.8:
        brakes = (600.0, 0.0, 300.0, 0.0)       # left-side pulse (yaw moment to the left)
    elif 1.5 <= phase < 1.8:
        brakes = (0.0, 600.0, 0.0, 300.0)
    else:
        brakes = (0.0, 0.0, 0.0, 0.0)
    return steer, brakes


def run_bench(scenario: str = "nominal", seconds: float | None = None, dt_s: float = 0.001,
              write_csv: bool = True) -> dict:
    """Step the model as fast as possible; returns realtime_factor and the figures behind it."""
    params = load_vehicle_params()
    sc = load_scenario(scenario)
    sim_time = float(seconds) if seconds is not None else sc.duration_s
    sim = VehicleSim(params, sc, dt_s=dt_s)
    n_steps = int(round(sim_time / sim.dt_s))
    steps_per_cycle = max(1, int(round(ECU_CYCLE_S / sim.dt_s)))
    fd, path = tempfile.mkstemp(prefix="plant_bench_truth_", suffix=".csv")
    os.close(fd)
    try:
        rec = TruthRecorder(path)
        step = sim.step
        append = rec.append
        set_command = sim.set_command
        t0 = time.perf_counter()
        for k in range(n_steps):
            if k % steps_per_cycle == 0:
                steer, brakes = command_at(k * sim.dt_s)
                set_command(steer, brakes)
            step()
            append(sim)
        wall = time.perf_counter() - t0
        t1 = time.perf_counter()
        if write_csv:
            rec.close()
        csv_write = time.perf_counter() - t1
        if not write_csv:
            rec.close()
    finally:
        os.unlink(path)
    finite = all(math.isfinite(v) for v in sim.truth_values())
    return {
        "scenario": sc.name,
        "realtime_factor": sim_time / wall,
        "steps": n_steps,
        "dt_s": sim.dt_s,
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "us_per_step": wall / n_steps * 1e6,
        "csv_write_s": csv_write,
        "realtime_factor_incl_csv": sim_time / (wall + csv_write),
        "truth_columns": len(sim.truth_columns),
        "final_state_finite": finite,
    }
