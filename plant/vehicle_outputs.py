"""What the plant's vehicle gives out: the ground-truth row of every step (TRUTH_COLUMNS, for
plant.truth) and the measurement it publishes on the bus, with sensor noise and bias if enabled."""

from __future__ import annotations

import math

from dbc.contract import VehicleState
from dbc.limits import WHEELS

_W = WHEELS
TRUTH_COLUMNS: tuple[str, ...] = (
    "time_s", "step",
    "x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps", "ax_mps2", "ay_mps2", "sideslip_rad",
    "steer_cmd_rad", "road_wheel_angle_rad", "road_wheel_rate_radps",
    "speed_set_mps", "drive_torque_nm", "drag_force_n", "wind_fy_n", "wind_mz_nm",
) + tuple(f"brake_cmd_{w}_nm" for w in _W) \
  + tuple(f"brake_pressure_{w}_bar" for w in _W) \
  + tuple(f"brake_torque_{w}_nm" for w in _W) \
  + tuple(f"wheel_speed_{w}_radps" for w in _W) \
  + tuple(f"{q}_{w}{u}" for w in _W for q, u in (("fx", "_n"), ("fy", "_n"), ("fz", "_n"),
                                                 ("kappa", ""), ("alpha", "_rad")))
"""Ground-truth columns, SI units in the names.

time_s, step: simulation time after the step and step counter. x_m, y_m, yaw_rad: CG pose in the
road frame. vx/vy_mps, yaw_rate_radps: body-frame velocities. ax/ay_mps2: body-frame acceleration
as an accelerometer at the CG measures it (vx' - vy r, vy' + vx r). sideslip_rad: atan(vy/vx).
steer_cmd_rad: road-wheel angle command as applied (after the angle clip);
road_wheel_angle_rad / _rate_radps: actuator output. speed_set_mps: speed controller set point;
drive_torque_nm: total front-axle drive torque (split equally). drag_force_n: aerodynamic drag
(> 0 opposes motion). wind_fy_n / wind_mz_nm: cross-wind side force (road -y is negative) and yaw
moment about the CG. brake_cmd_*_nm: commanded torque as received (clipped to >= 0);
brake_pressure_*_bar: actual pressure; brake_torque_*_nm: actual torque. wheel_speed_*_radps.
fx/fy_*_n: tyre forces in the wheel frame (fx along the wheel heading); fz_*_n: wheel load.
kappa_*: relaxed longitudinal slip (< 0 braking); alpha_*_rad: relaxed slip angle, > 0 when it
produces a force to the wheel's left.
"""


class VehicleOutputs:
    """The output half of plant.vehicle.VehicleSim (a mixin over its state attributes)."""

    def truth_values(self) -> list[float]:
        """The ground-truth row as a list in the order of truth_columns (fast path for recorders)."""
        vx = self.vx_mps
        row = [self.time_s, float(self.step_count), self.x_m, self.y_m, self.yaw_rad, vx, self.vy_mps,
               self.yaw_rate_radps, self.ax_mps2, self.ay_mps2,
               math.atan2(self.vy_mps, vx) if vx > 0.1 else 0.0,
               self.steer_cmd_rad, self.road_wheel_angle_rad, self.road_wheel_rate_radps,
               self.speed_set_mps, self.drive_torque_nm, self.drag_force_n, self.wind_fy_n, self.wind_mz_nm]
        row += self.brake_cmd_nm
        row += self.brake_pressure_bar
        row += self.brake_torque_nm
        row += self.wheel_speed_radps
        fx, fy, fz, kap, tal = self.fx_n, self.fy_n, self.fz_n, self.kappa, self.tan_alpha
        atan = math.atan
        for i in range(4):
            row += (fx[i], fy[i], fz[i], kap[i], atan(tal[i]))
        return row

    def truth_row(self) -> dict[str, float]:
        """Ground truth after the last step, keyed by truth_columns."""
        return dict(zip(self.truth_columns, self.truth_values()))

    def measurement(self, plant_step: int | None = None) -> VehicleState:
        """What the plant publishes: the state after the last step, with noise and bias if enabled."""
        step = self.step_count if plant_step is None else int(plant_step)
        vals = [self.vx_mps, self.vy_mps, self.yaw_rate_radps, self.yaw_rad, self.x_m, self.y_m,
                self.road_wheel_angle_rad, self.ax_mps2, self.ay_mps2]
        wheel = list(self.wheel_speed_radps)
        brake = list(self.brake_torque_nm)
        if self.noise:
            p = self.params
            g = self._rng.gauss
            sig = (p.noise_vx_mps, p.noise_vy_mps, p.noise_yaw_rate_radps, p.noise_yaw_rad, p.noise_position_m,
                   p.noise_position_m, p.noise_road_wheel_angle_rad, p.noise_accel_mps2, p.noise_accel_mps2)
            vals = [v + g(0.0, s) for v, s in zip(vals, sig)]
            b_r, b_ax, b_ay = self._bias
            vals[2] += b_r
            vals[7] += b_ax
            vals[8] += b_ay
            wheel = [w + g(0.0, p.noise_wheel_speed_radps) for w in wheel]
            brake = [max(0.0, b + g(0.0, p.noise_brake_torque_nm)) for b in brake]
        return VehicleState(
            plant_step=step, sim_time_s=self.time_s,
            vx_mps=vals[0], vy_mps=vals[1], yaw_rate_radps=vals[2], yaw_rad=vals[3], x_m=vals[4], y_m=vals[5],
            road_wheel_angle_rad=vals[6], brake_torque_nm=tuple(brake), wheel_speed_radps=tuple(wheel),
            ax_mps2=vals[7], ay_mps2=vals[8], drive_torque_nm=self.drive_torque_nm, frame_seq=self.frame_seq,
        )


__all__ = ["TRUTH_COLUMNS", "VehicleOutputs"]
