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


VEHICLE_FILE = CALIBRATIONS["identified"]   # the default calibration's file


def check_calibration() -> None:
    """Raise CalibrationError if HIL_ECU_CALIBRATION names no calibration (the CLIs call it first).
    The variable is read at each call, not at import, so a process that sets it for a run (a
    campaign worker) builds and loads the calibration it names."""
    calibration_file()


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


# The schema of the two files: section -> {key: type}. Unknown, missing and non-finite keys are
# refused in one line, as the plant's parameter file is (plant/params).
_VEHICLE_SCHEMA = {
    "mass": {"mass_kg": float, "yaw_inertia_kgm2": float},
    "geometry": {k: float for k in ("cg_to_front_axle_m", "cg_to_rear_axle_m", "track_front_m", "track_rear_m",
                                    "cg_height_m", "roll_centre_height_front_m", "roll_centre_height_rear_m",
                                    "roll_stiffness_front_nmprad", "roll_stiffness_rear_nmprad",
                                    "wheel_effective_radius_m", "half_width_m", "front_overhang_m")},
    "tyre": {k: float for k in ("cornering_stiffness_front_npr", "cornering_stiffness_rear_npr",
                                "longitudinal_stiffness_n", "dugoff_e_r_spm")},
    "brake": {k: float for k in ("lag_front_s", "lag_rear_s", "ibd_epsilon_nm")},
    "friction": {"usable_lateral": float, "usable_longitudinal": float},
}
_VEHICLE_OPTIONAL = {"friction"}     # without it: the friction the model assumes, mu g
_TUNING_SCHEMA = {
    "weights": {k: float for k in ("y", "psi", "yaw_rate", "road_wheel_angle", "vy", "brake_torque_act",
                                   "brake_torque_cal", "brake_torque_l1", "road_wheel_rate", "brake_torque_rate",
                                   "terminal_scale", "terminal_y", "vx_prebrake")},
    "soft": {"l1": float, "l2": float},
    "solver": {"hpipm_mode": str, "hpipm_iter_max": int, "hpipm_mu0": float, "hpipm_tol": float,
               "hpipm_tol_comp": float,
               "integrator_substeps": int, "expand": bool},
    "build": {"cc": str, "cflags": list, "blasfeo": str},
}


def _checked_sections(path: Path, schema: dict, optional: set = frozenset(), top_level: dict | None = None) -> dict:
    """The file's sections as {section: {key: value}}, every key known, present, of its type and,
    for numbers, finite; else CalibrationError naming the file, the key and what to do."""
    path = Path(path)
    try:
        d = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not valid TOML ({exc})") from None
    top_level = top_level or {}
    unknown = sorted(set(d) - set(schema) - set(top_level))
    if unknown:
        raise CalibrationError(f"{path}: unknown section or key {', '.join(unknown)}; known: {', '.join(list(schema) + list(top_level))}")
    out = {}
    for section, keys in schema.items():
        if section not in d:
            if section in optional:
                continue
            raise CalibrationError(f"{path}: missing section [{section}] (keys {', '.join(keys)})")
        values = d[section]
        extra = sorted(set(values) - set(keys))
        missing = [k for k in keys if k not in values]
        if extra:
            raise CalibrationError(f"{path}: [{section}] has unknown key(s) {', '.join(extra)}; known: {', '.join(keys)}")
        if missing:
            raise CalibrationError(f"{path}: [{section}] lacks {', '.join(missing)}")
        for key, kind in keys.items():
            value = values[key]
            if kind is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if kind is int and isinstance(value, float) and value.is_integer():
                value = int(value)
            if not isinstance(value, kind) or (kind in (int, float) and isinstance(value, bool)):
                raise CalibrationError(f"{path}: [{section}] {key} = {value!r} is not a {kind.__name__}")
            if kind is float and not math.isfinite(value):
                raise CalibrationError(f"{path}: [{section}] {key} = {value!r} is not finite")
            values[key] = value
        out[section] = values
    for key, kind in top_level.items():
        if key in d and not isinstance(d[key], kind):
            raise CalibrationError(f"{path}: {key} = {d[key]!r} is not a {kind.__name__}")
        out[key] = d.get(key)
    return out


def load_vehicle(path: Path | None = None) -> Vehicle:
    if path is None:
        path = calibration_file()
    d = _checked_sections(path, _VEHICLE_SCHEMA, _VEHICLE_OPTIONAL, top_level={"name": str})
    m, g, t, b = d["mass"], d["geometry"], d["tyre"], d["brake"]
    friction = d.get("friction", {})
    return Vehicle(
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
        friction_usable_lateral=friction.get("usable_lateral", 1.0),
        friction_usable_longitudinal=friction.get("usable_longitudinal", 1.0),
        name=d["name"] or Path(path).stem,
    )


def load_tuning(path: Path = CONTROLLER_FILE) -> Tuning:
    d = _checked_sections(path, _TUNING_SCHEMA)
    return Tuning(weights=dict(d["weights"]), soft_l1=d["soft"]["l1"], soft_l2=d["soft"]["l2"],
                  solver=dict(d["solver"]), build=dict(d["build"]))
