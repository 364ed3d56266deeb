"""Scenarios as data: one TOML file per run in plant/scenarios/ (copy one and edit it).

Road frame: x east along the road, y north (left). The subject vehicle's CG starts at
x = 0, y = 0, heading 0, at the set speed, at t = 0. It drives `lead_in_s` at the set speed
(pre-braking runs then brake for `prebrake_duration_s` at `prebrake_decel_mps2`), and the
lane change is triggered when its front bumper (CG + lf + front overhang) is
`trigger_gap_m` from the rear of the stationary lead vehicle.

Reference slope (docs/scenarios.md §3): k = logistic_slope_for_c2(C2, 25 m/s, C1).
- ref_slope = "nominal" (Sets 1-3, pre-braking, nominal): k of the nominal case, C2 = 5 at
  25 m/s (~0.154 1/m) whatever the run's speed and c2, so the path geometry (and the DTC
  geometry) is the same at every speed.
- ref_slope = "from_c2" (Set 4): k from the file's c2; the trigger gap and the inflection
  distance x_c are then scaled by k_nominal / k, so the stretched lane change keeps the same
  shape relative to the lead vehicle (a gentler lane change starts proportionally earlier).
  The file holds the nominal 30 m / 26 m; `Scenario` holds the scaled values.

Long runs: a `[track]` table (segment_length_m, speeds_kph, mus) makes the file a track of
manoeuvres in re-based local frames (plant/track.py); its duration_s may be hours. A single
manoeuvre must stay within the bus's position range (VEH_POSE.x) for its whole duration.

Plant options: `abs = true` switches on the plant's ABS (plant/abs.py) for the run; the key is
optional and defaults to false, as the paper's brake model has no ABS.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

from dbc.contract import ScenarioInfo
from dbc.reference import logistic_slope_for_c2

SCENARIO_DIR = Path(__file__).with_name("scenarios")
NOMINAL_C2 = 5.0                 # paper Table 7: C2 = 5 is the nominal case
NOMINAL_REF_SPEED_MPS = 25.0     # 90 km/h, the nominal speed at which C2 is read as peak a_y
SET_PREBRAKE = 5
SET_LIMIT = 6                    # Set 6: aggressive references beyond the paper (C2 6-10, 80/100 km/h, mu 0.5-0.9)
SET_PAPER_FIT = 7                # paper-fit family: the paper's sets with the geometry fitted to its nominal figures


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message is one line: what is wrong and what to do."""


@dataclass(frozen=True)
class Scenario:
    name: str
    path: str
    scenario_id: int
    set_id: int
    description: str
    speed_set_mps: float
    mu: float
    wind_speed_mps: float
    c2_mps2: float
    ref_slope_mode: str
    ref_amplitude_m: float
    ref_slope_per_m: float
    trigger_gap_m: float                    # effective (scaled for "from_c2")
    ref_inflection_after_trigger_m: float   # effective x_c (scaled for "from_c2")
    lead_length_m: float
    lead_width_m: float
    lead_center_y_m: float
    lead_in_s: float
    duration_s: float
    prebrake_decel_mps2: float
    prebrake_duration_s: float
    abs_enabled: bool = False               # plant option: ABS slip control (plant.abs); off as in the paper
    track: object = None                    # plant.track.TrackSpec: a track of manoeuvres; None: one manoeuvre

    @property
    def prebrake_start_x_m(self) -> float:
        """Road x of the CG where pre-braking starts: after lead_in_s at the set speed."""
        return self.speed_set_mps * self.lead_in_s

    @property
    def trigger_x_m(self) -> float:
        """Road x of the CG at the trigger (after lead-in and, if any, the pre-braking phase)."""
        x = self.speed_set_mps * self.lead_in_s
        if self.prebrake_decel_mps2 > 0.0:
            tp = self.prebrake_duration_s
            x += self.speed_set_mps * tp - 0.5 * self.prebrake_decel_mps2 * tp * tp
        return x

    @property
    def trigger_time_s(self) -> float:
        """Time of the trigger if the vehicle follows the nominal speed profile."""
        return self.lead_in_s + (self.prebrake_duration_s if self.prebrake_decel_mps2 > 0.0 else 0.0)

    def lead_rear_x_m(self, params=None) -> float:
        from plant.params import load_vehicle_params
        p = params if params is not None else load_vehicle_params()
        return self.trigger_x_m + p.lf_m + p.front_overhang_m + self.trigger_gap_m

    def bus_info(self, params=None) -> ScenarioInfo:
        """The scenario as the plant announces it on the bus (absolute road positions)."""
        return ScenarioInfo(
            scenario_id=self.scenario_id,
            set_id=self.set_id,
            speed_set_mps=self.speed_set_mps,
            mu_nominal=self.mu,
            wind_speed_mps=self.wind_speed_mps,
            c2_mps2=self.c2_mps2,
            ref_amplitude_m=self.ref_amplitude_m,
            ref_slope_per_m=self.ref_slope_per_m,
            ref_inflection_x_m=self.trigger_x_m + self.ref_inflection_after_trigger_m,
            trigger_x_m=self.trigger_x_m,
            lead_rear_x_m=self.lead_rear_x_m(params),
            lead_center_y_m=self.lead_center_y_m,
            lead_length_m=self.lead_length_m,
            lead_width_m=self.lead_width_m,
            prebrake_decel_mps2=self.prebrake_decel_mps2,
            prebrake_start_x_m=self.prebrake_start_x_m if self.prebrake_decel_mps2 > 0.0 else 0.0,
            duration_s=self.duration_s,
        )


# key -> (type, low, high, low inclusive); None bounds are open
_NUMERIC_KEYS = {
    "speed_kph": (0.0, 200.0, False),
    "mu": (0.0, 1.5, False),
    "wind_kph": (0.0, 150.0, True),
    "c2": (0.0, 20.0, False),
    "trigger_gap_m": (0.0, 500.0, False),
    "ref_amplitude_m": (0.0, 10.0, False),
    "ref_inflection_after_trigger_m": (0.0, 500.0, True),
    "lead_length_m": (0.0, 30.0, False),
    "lead_width_m": (0.0, 5.0, False),
    "lead_center_y_m": (-20.0, 20.0, True),
    "lead_in_s": (0.0, 60.0, True),
    "duration_s": (0.0, 41943.0, False),      # SCN_BRAKE.duration carries 11.6 h
    "prebrake_decel_mps2": (0.0, 10.0, True),
    "prebrake_duration_s": (0.0, 30.0, True),
}
_INT_KEYS = {"scenario_id": (0, 255), "set": (0, SET_PAPER_FIT)}
_STR_KEYS = {"ref_slope": ("nominal", "from_c2")}
_OPTIONAL = {"description", "abs", "track"}   # abs: optional, default false (the paper's brakes have no ABS)


def list_scenarios() -> list[str]:
    """Names of the shipped scenario files (file stems), sorted."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _resolve(name_or_path) -> Path:
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text or "\\" in text:
        path = Path(text)
        if not path.is_file():
            raise ScenarioError(f"scenario file {text!r} not found; give an existing .toml path or a name from `plant scenarios`")
        return path
    path = SCENARIO_DIR / f"{text}.toml"
    if not path.is_file():
        raise ScenarioError(f"unknown scenario {text!r}; `plant scenarios` lists the names")
    return path


def load_scenario(name_or_path) -> Scenario:
    """Load a scenario by name (a file in plant/scenarios) or by path to a .toml file."""
    path = _resolve(name_or_path)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc).splitlines()[0]
        raise ScenarioError(f"{path.name}: not valid TOML ({msg}); fix the syntax") from None
    known = set(_NUMERIC_KEYS) | set(_INT_KEYS) | set(_STR_KEYS) | _OPTIONAL
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ScenarioError(f"{path.name}: unknown key(s) {', '.join(unknown)}; remove or rename them (see nominal.toml)")
    missing = sorted((known - _OPTIONAL) - set(raw))
    if missing:
        raise ScenarioError(f"{path.name}: missing key(s) {', '.join(missing)}; add them (see nominal.toml)")
    vals: dict = {}
    for key, (lo, hi, lo_incl) in _NUMERIC_KEYS.items():
        v = raw[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ScenarioError(f"{path.name}: {key} = {v!r} must be a number; write e.g. {key} = 1.0")
        ok = (v >= lo if lo_incl else v > lo) and v <= hi
        if not ok:
            bracket = "[" if lo_incl else "("
            raise ScenarioError(f"{path.name}: {key} = {v} is out of range {bracket}{lo}, {hi}]; use a value inside it")
        vals[key] = float(v)
    for key, (lo, hi) in _INT_KEYS.items():
        v = raw[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise ScenarioError(f"{path.name}: {key} = {v!r} must be an integer; write e.g. {key} = 1")
        if not lo <= v <= hi:
            raise ScenarioError(f"{path.name}: {key} = {v} is out of range [{lo}, {hi}]; use a value inside it")
        vals[key] = v
    for key, allowed in _STR_KEYS.items():
        v = raw[key]
        if v not in allowed:
            raise ScenarioError(f"{path.name}: {key} = {v!r} must be one of {', '.join(map(repr, allowed))}")
        vals[key] = v
    description = raw.get("description", "")
    abs_enabled = raw.get("abs", False)
    if not isinstance(abs_enabled, bool):
        raise ScenarioError(f"{path.name}: abs = {abs_enabled!r} must be true or false")
    if not isinstance(description, str):
        raise ScenarioError(f"{path.name}: description must be a string")

    speed = vals["speed_kph"] / 3.6
    amp = vals["ref_amplitude_m"]
    k_nominal = logistic_slope_for_c2(NOMINAL_C2, NOMINAL_REF_SPEED_MPS, amp)
    gap = vals["trigger_gap_m"]
    x_c = vals["ref_inflection_after_trigger_m"]
    if vals["ref_slope"] == "from_c2":
        k = logistic_slope_for_c2(vals["c2"], NOMINAL_REF_SPEED_MPS, amp)
        gap *= k_nominal / k
        x_c *= k_nominal / k
    else:
        k = k_nominal
    decel, t_pb = vals["prebrake_decel_mps2"], vals["prebrake_duration_s"]
    if decel > 0.0 and t_pb <= 0.0:
        raise ScenarioError(f"{path.name}: prebrake_decel_mps2 > 0 needs prebrake_duration_s > 0; set the braking time")
    if decel * t_pb >= speed:
        raise ScenarioError(f"{path.name}: pre-braking {decel} m/s^2 for {t_pb} s would stop the vehicle; lower either")
    sc = Scenario(
        name=path.stem, path=str(path), scenario_id=vals["scenario_id"], set_id=vals["set"],
        description=description, speed_set_mps=speed, mu=vals["mu"], wind_speed_mps=vals["wind_kph"] / 3.6,
        c2_mps2=vals["c2"], ref_slope_mode=vals["ref_slope"], ref_amplitude_m=amp, ref_slope_per_m=k,
        trigger_gap_m=gap, ref_inflection_after_trigger_m=x_c, lead_length_m=vals["lead_length_m"],
        lead_width_m=vals["lead_width_m"], lead_center_y_m=vals["lead_center_y_m"], lead_in_s=vals["lead_in_s"],
        duration_s=vals["duration_s"], prebrake_decel_mps2=decel, prebrake_duration_s=t_pb,
        abs_enabled=abs_enabled,
    )
    if "track" in raw:
        from plant.track import parse_track
        sc = replace(sc, track=parse_track(raw["track"], path.name, ScenarioError))
    if sc.duration_s <= sc.trigger_time_s:
        raise ScenarioError(f"{path.name}: duration_s = {sc.duration_s} ends before the trigger at "
                            f"{sc.trigger_time_s:.2f} s; make it longer")
    x_max = _pose_x_max()
    if sc.track is None and sc.speed_set_mps * sc.duration_s > x_max:
        raise ScenarioError(f"{path.name}: {sc.speed_set_mps * sc.duration_s:.0f} m of driving in {sc.duration_s:g} s passes the "
                            f"bus's position range (VEH_POSE.x <= {x_max:.0f} m); shorten it or make it a track ([track], see track.toml)")
    return sc


def _pose_x_max() -> float:
    from dbc.codec import load_contract
    return load_contract().spec("VEH_POSE").db_message.get_signal_by_name("x").maximum


__all__ = ["Scenario", "ScenarioError", "list_scenarios", "load_scenario", "SCENARIO_DIR"]
