"""Optional ABS of the plant: rule-based slip control per wheel (off unless the scenario asks).

The paper's brake model has no ABS, so the default runs keep the raw brake path; a scenario
with `abs = true` gets this controller between the brake demand and the wheel cylinder.

Scheme (the classic two-threshold ABS cycle): every `abs_cycle_s` the wheel slip
s = 1 - omega r / V_cx (V_cx: the wheel centre's speed along the wheel) is compared with the
thresholds of sedan.toml [abs]; above `abs_slip_release` the wheel is in RELEASE (the outlet
valve dumps its pressure at the axle's pressure-rate limit), below `abs_slip_reapply` it is back
in APPLY (the pressure follows the demand through the normal dead time, lag and rate limit);
in between the state holds (hysteresis). Below `abs_min_speed_mps` the ABS is passive, as real
ones are near standstill. Pure scalar Python: called once per plant step.
"""

from __future__ import annotations


class Abs:
    """Per-wheel ABS state machine; `update` decides, `limit` applies the decision to a pressure."""

    def __init__(self, params, dt_s: float):
        p = params
        self.cycle_steps = max(1, int(round(p.abs_cycle_s / dt_s)))
        self.slip_release = p.abs_slip_release
        self.slip_reapply = p.abs_slip_reapply
        self.min_speed_mps = p.abs_min_speed_mps
        self.wheel_radius_m = p.wheel_radius_m
        self.dump_bar_per_step = (p.pressure_rate_max_front_barps * dt_s,) * 2 + (p.pressure_rate_max_rear_barps * dt_s,) * 2
        self.reset()

    def reset(self) -> None:
        self.release = [False] * 4
        self.release_count = [0] * 4     # RELEASE entries per wheel (ABS cycles), for the truth/tests
        self._k = 0

    def update(self, wheel_speed_radps, wheel_vcx_mps) -> None:
        """Once per plant step: every cycle_steps, re-decide each wheel's state from its slip."""
        self._k += 1
        if self._k < self.cycle_steps:
            return
        self._k = 0
        r = self.wheel_radius_m
        for i in range(4):
            v = wheel_vcx_mps[i]
            if v < self.min_speed_mps:
                self.release[i] = False
                continue
            slip = 1.0 - wheel_speed_radps[i] * r / v
            if slip > self.slip_release:
                if not self.release[i]:
                    self.release_count[i] += 1
                self.release[i] = True
            elif slip < self.slip_reapply:
                self.release[i] = False

    def limit(self, i: int, pressure_prev_bar: float, pressure_new_bar: float) -> float:
        """The wheel's pressure after this step: dumped while in RELEASE, else as the brake path made it."""
        if not self.release[i]:
            return pressure_new_bar
        p = pressure_prev_bar - self.dump_bar_per_step[i]
        if p > pressure_new_bar:
            p = pressure_new_bar
        return p if p > 0.0 else 0.0


__all__ = ["Abs"]
