"""Vehicle parameters of the plant: one TOML file per vehicle, loaded into a frozen dataclass.

The file (default: sedan.toml beside this module) groups keys in tables for reading; the
loader flattens them, so every key is unique across tables and maps to one field below.
Each value's source is a comment in the file. Derived quantities are properties.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from dbc.limits import GRAVITY_MPS2

DEFAULT_PARAMS_PATH = Path(__file__).with_name("sedan.toml")


class ParamsError(ValueError):
    """A parameter file that cannot be used; the message is one line saying what to fix."""


@dataclass(frozen=True)
class VehicleParams:
    # mass
    mass_kg: float
    yaw_inertia_kgm2: float
    # geometry
    lf_m: float
    lr_m: float
    track_front_m: float
    track_rear_m: float
    cg_height_m: float
    front_overhang_m: float
    body_length_m: float
    body_width_m: float
    # suspension
    roll_centre_height_front_m: float
    roll_centre_height_rear_m: float
    roll_stiffness_front_nmprad: float
    roll_stiffness_rear_nmprad: float
    load_transfer_lag_s: float
    # wheels
    wheel_radius_m: float
    wheel_inertia_kgm2: float
    rolling_resistance_coeff: float
    # tyre (Magic Formula, Pacejka 2006 Table A3.1)
    fz_nominal_n: float
    pcx1: float
    pdx1: float
    pdx2: float
    pex1: float
    pex2: float
    pex3: float
    pkx1: float
    pkx2: float
    pkx3: float
    pcy1: float
    pdy1: float
    pdy2: float
    pey1: float
    pey2: float
    pky1: float
    pky2: float
    pky4: float
    rbx1: float
    rbx2: float
    rcx1: float
    rby1: float
    rby2: float
    rcy1: float
    mu_ref_x: float
    mu_ref_y: float
    lambda_ky_front: float
    lambda_ky_rear: float
    relaxation_length_lateral_m: float
    relaxation_length_longitudinal_m: float
    low_speed_threshold_mps: float
    # aero
    air_density_kgpm3: float
    drag_coefficient: float
    frontal_area_m2: float
    side_force_slope_per_rad: float
    wind_force_arm_m: float
    # brakes
    dead_time_front_s: float
    lag_front_s: float
    pressure_rate_max_front_barps: float
    dead_time_rear_s: float
    lag_rear_s: float
    pressure_rate_max_rear_barps: float
    pressure_max_bar: float
    torque_gain_front_nmpbar: float
    torque_gain_rear_nmpbar: float
    # steering actuator
    natural_frequency_hz: float
    damping_ratio: float
    # powertrain / speed controller
    drive_torque_max_nm: float
    speed_kp_nm_per_mps: float
    speed_ki_nm_per_m: float
    drive_power_max_w: float
    drive_yield_brake_cmd_nm: float
    # ABS (plant option) and standstill
    abs_cycle_s: float
    abs_slip_release: float
    abs_slip_reapply: float
    abs_min_speed_mps: float
    standstill_speed_mps: float
    # sensors
    noise_vx_mps: float
    noise_vy_mps: float
    noise_yaw_rate_radps: float
    noise_yaw_rad: float
    noise_position_m: float
    noise_road_wheel_angle_rad: float
    noise_wheel_speed_radps: float
    noise_accel_mps2: float
    noise_brake_torque_nm: float
    bias_yaw_rate_radps: float
    bias_ax_mps2: float
    bias_ay_mps2: float

    # --- derived -----------------------------------------------------------------------------
    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    @property
    def static_wheel_load_front_n(self) -> float:
        """Static load on one front wheel [N]."""
        return self.mass_kg * GRAVITY_MPS2 * self.lr_m / (2.0 * self.wheelbase_m)

    @property
    def static_wheel_load_rear_n(self) -> float:
        return self.mass_kg * GRAVITY_MPS2 * self.lf_m / (2.0 * self.wheelbase_m)

    @property
    def brake_torque_max_front_nm(self) -> float:
        return self.torque_gain_front_nmpbar * self.pressure_max_bar

    @property
    def brake_torque_max_rear_nm(self) -> float:
        return self.torque_gain_rear_nmpbar * self.pressure_max_bar

    def cornering_stiffness_n_per_rad(self, fz_n: float, axle: str = "front") -> float:
        """Magic Formula cornering stiffness K_ya of one tyre at load fz_n (incl. LKY)."""
        lam = self.lambda_ky_front if axle == "front" else self.lambda_ky_rear
        z = fz_n / (self.pky2 * self.fz_nominal_n)
        return abs(self.pky1) * self.fz_nominal_n * math.sin(self.pky4 * math.atan(z)) * lam

    def axle_cornering_stiffness_n_per_rad(self) -> tuple[float, float]:
        """(front, rear) axle cornering stiffness at static loads [N/rad]."""
        return (2.0 * self.cornering_stiffness_n_per_rad(self.static_wheel_load_front_n, "front"),
                2.0 * self.cornering_stiffness_n_per_rad(self.static_wheel_load_rear_n, "rear"))

    @property
    def understeer_gradient_rad_per_mps2(self) -> float:
        """Linear understeer gradient K_us = m/L (lr/C_f - lf/C_r) from the static axle stiffness."""
        cf, cr = self.axle_cornering_stiffness_n_per_rad()
        return self.mass_kg / self.wheelbase_m * (self.lr_m / cf - self.lf_m / cr)


_FIELDS = {f.name for f in dataclasses.fields(VehicleParams)}


def load_vehicle_params(path: str | Path | None = None) -> VehicleParams:
    """Load a vehicle parameter TOML file (default: the mid-size FWD sedan)."""
    path = Path(path) if path is not None else DEFAULT_PARAMS_PATH
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except FileNotFoundError:
        raise ParamsError(f"vehicle parameter file {str(path)!r} not found; pass an existing .toml path") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParamsError(f"vehicle parameter file {str(path)!r} is not valid TOML ({exc}); fix its syntax") from None
    flat: dict[str, float] = {}
    for table, content in raw.items():
        items = content.items() if isinstance(content, dict) else [(table, content)]
        for key, value in items:
            if key in flat:
                raise ParamsError(f"{path}: key {key!r} appears twice; keys must be unique across tables")
            flat[key] = value
    unknown = sorted(set(flat) - _FIELDS)
    missing = sorted(_FIELDS - set(flat))
    if unknown:
        raise ParamsError(f"{path}: unknown key(s) {', '.join(unknown)}; remove or rename them")
    if missing:
        raise ParamsError(f"{path}: missing key(s) {', '.join(missing)}; add them (see sedan.toml)")
    for key, value in flat.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParamsError(f"{path}: {key} = {value!r} must be a finite number")
        flat[key] = float(value)
    params = VehicleParams(**flat)
    for key in ("mass_kg", "yaw_inertia_kgm2", "lf_m", "lr_m", "track_front_m", "track_rear_m",
                "wheel_radius_m", "wheel_inertia_kgm2", "fz_nominal_n", "relaxation_length_lateral_m",
                "relaxation_length_longitudinal_m", "low_speed_threshold_mps", "lag_front_s", "lag_rear_s",
                "pressure_max_bar", "natural_frequency_hz", "damping_ratio", "mu_ref_x", "mu_ref_y",
                "load_transfer_lag_s", "drive_power_max_w", "abs_cycle_s", "abs_slip_release"):
        if getattr(params, key) <= 0.0:
            raise ParamsError(f"{path}: {key} must be > 0, got {getattr(params, key)}")
    return params


__all__ = ["VehicleParams", "ParamsError", "load_vehicle_params", "DEFAULT_PARAMS_PATH"]
