"""Physical limits and timing shared by the ECU's constraints and the plant's safety gate.

One place for each constant (defence in depth, as openpilot's controls and panda's safety
modes share their limits): the NMPC constrains itself to these values and
the actuator-side gate in the plant enforces them with a small margin on top.
Sources are Chowdhri et al. 2021 (docs/models.md §4.3, docs/scenarios.md §5) unless stated.
"""

import math

# --- ECU cycle -------------------------------------------------------------------
ECU_CYCLE_S = 0.035            # paper §4.2: t_s chosen to match the other ECUs' cycle
HORIZON_STEPS = 30             # paper §4.2: N_p = 30 (1.05 s)

# --- steering --------------------------------------------------------------------
STEERING_RATIO = 15.0          # docs/scenarios.md §5 assumption (Toyota C/D segment 13.5-16)
# (10): the extracted "+-17 deg" SWA is physically inconsistent with a_y,max 5.83 m/s^2;
# docs/scenarios.md §5 takes +-170 deg SWA.
STEERING_WHEEL_ANGLE_MAX_RAD = math.radians(170.0)
ROAD_WHEEL_ANGLE_MAX_RAD = STEERING_WHEEL_ANGLE_MAX_RAD / STEERING_RATIO
# (11): +-800 deg/s at the steering wheel
STEERING_WHEEL_RATE_MAX_RADPS = math.radians(800.0)
ROAD_WHEEL_RATE_MAX_RADPS = STEERING_WHEEL_RATE_MAX_RADPS / STEERING_RATIO

# --- brakes (13)-(16) -----------------------------------------------------------------
BRAKE_TORQUE_MAX_FRONT_NM = 4900.0
BRAKE_TORQUE_MAX_REAR_NM = 1610.0
BRAKE_TORQUE_RATE_MAX_FRONT_NMPS = 7000.0
BRAKE_TORQUE_RATE_MAX_REAR_NMPS = 5550.0
WHEELS = ("fl", "fr", "rl", "rr")
BRAKE_TORQUE_MAX_NM = (BRAKE_TORQUE_MAX_FRONT_NM, BRAKE_TORQUE_MAX_FRONT_NM,
                       BRAKE_TORQUE_MAX_REAR_NM, BRAKE_TORQUE_MAX_REAR_NM)
BRAKE_TORQUE_RATE_MAX_NMPS = (BRAKE_TORQUE_RATE_MAX_FRONT_NMPS, BRAKE_TORQUE_RATE_MAX_FRONT_NMPS,
                              BRAKE_TORQUE_RATE_MAX_REAR_NMPS, BRAKE_TORQUE_RATE_MAX_REAR_NMPS)

# --- vehicle-state envelope (7)-(9) -----------------------------------------------------
SPEED_MIN_MPS = 5.0            # docs/scenarios.md §5 assumption: keeps 1/vx terms conditioned
SPEED_MAX_MPS = 30.0           # just above the 100 km/h top test speed
SIDESLIP_MAX_RAD = math.radians(5.0)        # (8)
SIDESLIP_RATE_MAX_RADPS = math.radians(25.0)  # (9)
GRAVITY_MPS2 = 9.81

# --- actuator-side safety gate (plant) ------------------------------------------------------
# The gate is looser than the controller by these margins so that a command the
# NMPC considers feasible is never blocked (opendbc "fudges" its limits the same way).
GATE_ANGLE_MARGIN_RAD = math.radians(0.5)
GATE_RATE_MARGIN = 1.25        # factor on per-frame rate limits (quantisation, timing jitter)
GATE_COMMAND_TIMEOUT_CYCLES = 3  # no valid command for 3 ECU cycles -> release brakes, hold steering
GATE_BRAKE_RELEASE_NMPS = 10000.0  # release ramp of the brakes after a command timeout

# --- receive checks (both ends) ----------------------------------------------------------------
RX_TIMEOUT_CYCLE_MULTIPLE = 10   # openpilot/opendbc: a message is stale after 10 of its periods
RX_COUNTER_FAIL_LIMIT = 5        # counter_fail hysteresis: invalid at 5, -1 per good frame

# --- re-meeting after a gate release (lost commands) -----------------------------------------
# Sent minus applied (VEH_BRAKE) brake torque beyond this on a wheel means the gate has released:
# the ECU then starts its rate limits from the applied torques. Above rate x (dead time + lag) of
# the front brakes (7000 N m/s x 80 ms = 560 N m), which a clean run stays within (nominal: 218 N m).
# The gate, while released, accepts commands this far above what it applied lately, so that an
# ECU that has not yet seen the release (gap below this) is not locked out either.
BRAKE_REMEET_GAP_NM = 600.0
