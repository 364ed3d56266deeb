"""The ECU's calibration and tuning, read from ecu/config/*.toml.

Two kinds of file on purpose: the vehicle calibration is what the ECU believes about the car
(its own, never the plant's parameter file), controller.toml is the NMPC tuning. Both shape the
generated solver, so ecu.codegen hashes their bytes.

Named vehicle calibrations (environment variable HIL_ECU_CALIBRATION, read once at import, so
set it before starting the ECU or a campaign):
  identified (default)  vehicle.toml: identified from the car by `hil identify`
  paper                 vehicle_paper.toml: the assumed parameter set (axle stiffnesses
                        120/140 kN/rad, friction limits at mu g), as before identification
  a path to a .toml     any other calibration file of the same layout
No CasADi here: the runtime imports this module.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "config"
CALIBRATIONS = {"identified": CONFIG_DIR / "vehicle.toml", "paper": CONFIG_DIR / "vehicle_paper.toml"}
CALIBRATION_ENV = "HIL_ECU_CALIBRATION"
CONTROLLER_FILE = CONFIG_DIR / "controller.toml"


class CalibrationError(ValueError):
    """An unknown calibration name or a missing file; the message says what to use instead."""


def calibration_file(name: str | None = None) -> Path:
    """The vehicle calibration file for `name` (default: $HIL_ECU_CALIBRATION or "identified")."""
    name = name or os.environ.get(CALIBRATION_ENV) or "identified"
    if name in CALIBRATIONS:
        return CALIBRATIONS[name]
    path = Path(name)
    if path.suffix == ".toml" and path.is_file():
        return path.resolve()
    raise CalibrationError(f"{CALIBRATION_ENV}={name!r}: not a calibration name ({', '.join(CALIBRATIONS)}) "
                           f"nor an existing .toml file; set one of those or unset it")


try:
    VEHICLE_FILE = calibration_file()
    CALIBRATION_PROBLEM: str | None = None
except CalibrationError as _exc:         # reported by load_vehicle and the CLIs, not as an import traceback
    VEHICLE_FILE = CALIBRATIONS["identified"]
    CALIBRATION_PROBLEM = str(_exc)


def check_calibration() -> None:
    """Raise CalibrationError if HIL_ECU_CALIBRATION names no calibration (the CLIs call it first)."""
    if CALIBRATION_PROBLEM:
        raise CalibrationError(CALIBRATION_PROBLEM)


@dataclass(frozen=True)
class Vehicle:
    mass_kg: float
    yaw_inertia_kgm2: float
    lf_m: float
    lr_m: float
    track_front_m: float
    track_rear_m: float
    cg_height_m: float
    roll_centre_height_front_m: float
    roll_centre_height_rear_m: float
    roll_stiffness_front_nmprad: float
    roll_stiffness_rear_nmprad: float
    wheel_radius_m: float
    half_width_m: float
    front_overhang_m: float
    c_alpha_front_npr: float
    c_alpha_rear_npr: float
    c_kappa_n: float
    dugoff_e_r_spm: float
    brake_lag_front_s: float
    brake_lag_rear_s: float
    ibd_epsilon_nm: float
    friction_usable_lateral: float = 1.0       # peak a_y / (mu g) the car reaches (mu g: 1.0)
    friction_usable_longitudinal: float = 1.0  # peak deceleration / (mu g)
    name: str = ""

    @property
    def friction_scale(self) -> float:
        """Factor on the announced mu in the ECU's friction constraints and Dugoff: the model's
        friction circles are isotropic, so they take the smaller (binding) of the two fractions."""
        return min(self.friction_usable_lateral, self.friction_usable_longitudinal)

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    def static_wheel_loads_n(self, g: float) -> tuple:
        """(fl, fr, rl, rr) static normal loads [N]."""
        L = self.wheelbase_m
        front = self.mass_kg * g * self.lr_m / (2.0 * L)
        rear = self.mass_kg * g * self.lf_m / (2.0 * L)
        return (front, front, rear, rear)

    def lateral_transfer_gains(self, g: float) -> tuple:
        """Per-axle gains G_f, G_r [kg m / m]: F_zy,axle = m a_y G_axle (paper (22)-(23))."""
        L = self.wheelbase_m
        kf, kr = self.roll_stiffness_front_nmprad, self.roll_stiffness_rear_nmprad
        hrf, hrr = self.roll_centre_height_front_m, self.roll_centre_height_rear_m
        h = self.cg_height_m - (self.lr_m * hrf + self.lf_m * hrr) / L
        denom = kf + kr - self.mass_kg * g * h
        gf = (self.lr_m * hrf / L + kf * h / denom) / self.track_front_m
        gr = (self.lf_m * hrr / L + kr * h / denom) / self.track_rear_m
        return gf, gr


@dataclass(frozen=True)
class Tuning:
    weights: dict
    soft_l1: float
    soft_l2: float
    solver: dict
    build: dict


def load_vehicle(path: Path | None = None) -> Vehicle:
    if path is None:
        check_calibration()
        path = VEHICLE_FILE
    d = tomllib.loads(Path(path).read_text())
    m, g, t, b = d["mass"], d["geometry"], d["tyre"], d["brake"]
    veh = Vehicle(
        mass_kg=m["mass_kg"], yaw_inertia_kgm2=m["yaw_inertia_kgm2"],
        lf_m=g["cg_to_front_axle_m"], lr_m=g["cg_to_rear_axle_m"],
        track_front_m=g["track_front_m"], track_rear_m=g["track_rear_m"],
        cg_height_m=g["cg_height_m"],
        roll_centre_height_front_m=g["roll_centre_height_front_m"],
        roll_centre_height_rear_m=g["roll_centre_height_rear_m"],
        roll_stiffness_front_nmprad=g["roll_stiffness_front_nmprad"],
        roll_stiffness_rear_nmprad=g["roll_stiffness_rear_nmprad"],
        wheel_radius_m=g["wheel_effective_radius_m"],
        half_width_m=g["half_width_m"], front_overhang_m=g["front_overhang_m"],
        c_alpha_front_npr=t["cornering_stiffness_front_npr"],
        c_alpha_rear_npr=t["cornering_stiffness_rear_npr"],
        c_kappa_n=t["longitudinal_stiffness_n"], dugoff_e_r_spm=t["dugoff_e_r_spm"],
        brake_lag_front_s=b["lag_front_s"], brake_lag_rear_s=b["lag_rear_s"],
        ibd_epsilon_nm=b["ibd_epsilon_nm"],
        friction_usable_lateral=float(d.get("friction", {}).get("usable_lateral", 1.0)),
        friction_usable_longitudinal=float(d.get("friction", {}).get("usable_longitudinal", 1.0)),
        name=str(d.get("name", Path(path).stem)),
    )
    for k, v in veh.__dict__.items():
        if k != "name" and not math.isfinite(v):
            raise ValueError(f"{path}: {k} is not finite")
    return veh


def load_tuning(path: Path = CONTROLLER_FILE) -> Tuning:
    d = tomllib.loads(Path(path).read_text())
    return Tuning(weights=dict(d["weights"]), soft_l1=float(d["soft"]["l1"]),
                  soft_l2=float(d["soft"]["l2"]), solver=dict(d["solver"]), build=dict(d["build"]))
