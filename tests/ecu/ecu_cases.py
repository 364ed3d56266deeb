"""Test cases shared by the ECU tests (a plain module: tests/ has no packages)."""

from dbc.contract import ScenarioInfo, VehicleState
from dbc.reference import logistic_slope_for_c2


def scenario(amplitude=3.5, speed=25.0, mu=0.9, prebrake=0.0, **kw) -> ScenarioInfo:
    d = dict(scenario_id=1, set_id=1, speed_set_mps=speed, mu_nominal=mu, wind_speed_mps=0.0, c2_mps2=5.0,
             ref_amplitude_m=amplitude,
             ref_slope_per_m=logistic_slope_for_c2(5.0, speed, abs(amplitude) or 3.5),
             ref_inflection_x_m=86.0, trigger_x_m=60.0, lead_rear_x_m=91.95, lead_center_y_m=0.0,
             lead_length_m=4.6, lead_width_m=1.8, prebrake_decel_mps2=prebrake,
             prebrake_start_x_m=10.0 if prebrake else 0.0, duration_s=8.0)
    d.update(kw)
    return ScenarioInfo(**d)


def state(vx=25.0, vy=0.0, r=0.0, psi=0.0, x=70.0, y=0.0, delta=0.0, tb=(0.0, 0.0, 0.0, 0.0), ax=0.0, ay=0.0,
          drive=0.0, **kw) -> VehicleState:
    d = dict(plant_step=0, sim_time_s=0.0, vx_mps=vx, vy_mps=vy, yaw_rate_radps=r, yaw_rad=psi, x_m=x, y_m=y,
             road_wheel_angle_rad=delta, brake_torque_nm=tuple(tb), wheel_speed_radps=(vx / 0.31,) * 4,
             ax_mps2=ax, ay_mps2=ay, drive_torque_nm=drive)
    d.update(kw)
    return VehicleState(**d)
