"""A track: evasive lane changes around lead vehicles every `segment_length_m`, for as long as
the scenario's duration_s, with speed and mu stepping through lists.

Each manoeuvre is the single scenario's geometry in a local road frame of its own (x = 0 where
the segment starts, y = 0 in the lane the SV is in; the lead stands in that lane). Manoeuvre j
changes lane to the left (+C1) when j is even and to the right (-C1) when it is odd, so the SV
weaves left and right. When the SV's CG passes the end of a segment the plant re-bases: x is
shifted back by the segment length and y by the lane offset, the next manoeuvre is announced
in its frame (SCN_BRAKE.frame_seq) and the samples carry the new frame (VEH_TIME.frame_seq):
positions stay within the DBC's VEH_POSE range at 2 mm whatever the run's length.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from dbc.messages import FRAME_MODULO

MIN_RECOVERY_M = 60.0        # after the lead's front: room for the lane change to settle before the re-base


@dataclass(frozen=True)
class TrackSpec:
    segment_length_m: float
    speeds_kph: tuple
    mus: tuple


def parse_track(table, file_name: str, error) -> TrackSpec:
    """The `[track]` table of a scenario file; `error` builds the one-line ScenarioError."""
    if not isinstance(table, dict):
        raise error(f"{file_name}: track must be a table ([track]) with segment_length_m, speeds_kph, mus")
    unknown = sorted(set(table) - {"segment_length_m", "speeds_kph", "mus"})
    if unknown:
        raise error(f"{file_name}: unknown key(s) {', '.join(unknown)} in [track]; use segment_length_m, speeds_kph, mus")
    try:
        length = table["segment_length_m"]
        speeds, mus = table["speeds_kph"], table["mus"]
    except KeyError as exc:
        raise error(f"{file_name}: [track] needs {exc.args[0]}; add it (see track.toml)") from None

    def numbers(name, values, lo, hi):
        if not isinstance(values, list) or not values or any(isinstance(v, bool) or not isinstance(v, (int, float))
                                                             or not math.isfinite(v) or not lo < v <= hi for v in values):
            raise error(f"{file_name}: [track] {name} must be a non-empty list of numbers in ({lo}, {hi}]")
        return tuple(float(v) for v in values)

    if isinstance(length, bool) or not isinstance(length, (int, float)) or not 0 < length <= 1000:
        raise error(f"{file_name}: [track] segment_length_m = {length!r} must be a number in (0, 1000]")
    return TrackSpec(float(length), numbers("speeds_kph", speeds, 0.0, 200.0), numbers("mus", mus, 0.0, 1.5))


def manoeuvre(base, j: int):
    """The Scenario of manoeuvre j (its own local frame) from the track's base scenario."""
    spec = base.track
    amp = abs(base.ref_amplitude_m) * (1.0 if j % 2 == 0 else -1.0)
    return dataclasses.replace(base, speed_set_mps=spec.speeds_kph[j % len(spec.speeds_kph)] / 3.6,
                               mu=spec.mus[j % len(spec.mus)], ref_amplitude_m=amp)


def check_geometry(base, params, error) -> None:
    """Every manoeuvre must end (lead passed, room to settle) before its segment does."""
    spec = base.track
    for j in range(max(len(spec.speeds_kph), len(spec.mus)) * 2):
        sc = manoeuvre(base, j)
        end = sc.lead_rear_x_m(params) + sc.lead_length_m + MIN_RECOVERY_M
        if end > spec.segment_length_m:
            raise error(f"{base.name}: manoeuvre {j} needs {end:.0f} m but segment_length_m = {spec.segment_length_m:g}; "
                        f"make the segments longer or lead_in_s shorter")


class Track:
    """The plant side of a track: which manoeuvre is on, and the re-base when a segment ends."""

    def __init__(self, base, params):
        self.base, self.params = base, params
        self.index = 0
        self.scenario = manoeuvre(base, 0)

    @property
    def frame_seq(self) -> int:
        return self.index % FRAME_MODULO

    def info(self):
        return dataclasses.replace(self.scenario.bus_info(self.params), frame_seq=self.frame_seq)

    def due(self, x_m: float) -> bool:
        return x_m >= self.base.track.segment_length_m

    def advance(self):
        """The next manoeuvre; returns the frame shift (dx, dy) from the old frame to the new."""
        shift = (self.base.track.segment_length_m, self.scenario.ref_amplitude_m)
        self.index += 1
        self.scenario = manoeuvre(self.base, self.index)
        return shift
