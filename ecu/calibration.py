"""The ECU's calibration and tuning, read from ecu/config/*.toml.

Two files on purpose: vehicle.toml is what the ECU believes about the car (its own
calibration, never the plant's parameter file), controller.toml is the NMPC tuning.
Both shape the generated solver, so ecu.codegen hashes their bytes.
No CasADi here: the runtime imports this module.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "config"
VEHICLE_FILE = CONFIG_DIR / "vehicle.toml"
CONTROLLER_FILE = CONFIG_DIR / "controller.toml"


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


def load_vehicle(path: Path = VEHICLE_FILE) -> Vehicle:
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
    )
    for k, v in veh.__dict__.items():
        if not math.isfinite(v):
            raise ValueError(f"{path}: {k} is not finite")
    return veh


def load_tuning(path: Path = CONTROLLER_FILE) -> Tuning:
    d = tomllib.loads(Path(path).read_text())
    return Tuning(weights=dict(d["weights"]), soft_l1=float(d["soft"]["l1"]),
                  soft_l2=float(d["soft"]["l2"]), solver=dict(d["solver"]), build=dict(d["build"]))
