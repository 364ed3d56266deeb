"""Typed views of what crosses the bus, decoded from the DBC by dbc.codec.

These are the only data types ECU and plant share. Units are SI and in the names.
Wheel order everywhere: fl, fr, rl, rr (dbc.limits.WHEELS).
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class VehicleState:
    """One consistent plant snapshot: all VEH_* frames of one plant step."""
    plant_step: int                 # plant step counter common to the frames of this snapshot
    sim_time_s: float               # plant simulation time of the snapshot
    vx_mps: float                   # longitudinal speed, body frame
    vy_mps: float                   # lateral speed, body frame (+ left)
    yaw_rate_radps: float           # + counter-clockwise (left)
    yaw_rad: float                  # heading in the road frame
    x_m: float                      # road-frame position of the CG (x east, along the road)
    y_m: float                      # road-frame position of the CG (+ left / north)
    road_wheel_angle_rad: float     # actual (measured) road-wheel angle, + left
    brake_torque_nm: tuple          # actual brake torque per wheel (fl, fr, rl, rr)
    wheel_speed_radps: tuple        # wheel angular speed per wheel (fl, fr, rl, rr)
    ax_mps2: float                  # body-frame longitudinal acceleration (accelerometer)
    ay_mps2: float                  # body-frame lateral acceleration (accelerometer)
    drive_torque_nm: float          # total drive torque at the front axle (FWD), split equally
    frame_seq: int = 0              # local road frame of x/y (mod 16, +1 per re-base; VEH_TIME.frame_seq)


@dataclass(frozen=True)
class ScenarioInfo:
    """The scenario as the plant announces it: enough to rebuild reference and every KPI."""
    scenario_id: int
    set_id: int                     # 1..4 paper sets, 5 = pre-braking, 0 = other/user
    speed_set_mps: float            # initial and set speed
    mu_nominal: float               # road friction coefficient
    wind_speed_mps: float           # cross-wind speed (blowing towards -y, south)
    c2_mps2: float                  # paper's aggressiveness C2, read as peak reference a_y
    ref_amplitude_m: float          # C1: lateral offset of the lane change
    ref_slope_per_m: float          # k of the logistic, 1/m
    ref_inflection_x_m: float       # road x of the logistic's inflection
    trigger_x_m: float              # road x of the SV CG when the 30 m gap is reached
    lead_rear_x_m: float            # road x of the lead vehicle's rear bumper (stationary)
    lead_center_y_m: float          # road y of the lead vehicle's centre line
    lead_length_m: float
    lead_width_m: float
    prebrake_decel_mps2: float      # deceleration demand of the pre-braking phase (0: none)
    prebrake_start_x_m: float       # road x where pre-braking starts (ends at trigger_x_m)
    duration_s: float               # scenario length in simulation time
    frame_seq: int = 0              # local road frame whose positions this gives (SCN_BRAKE.frame_seq)
