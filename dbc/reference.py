"""The lane-change reference defined by the SCENARIO_REF message.

Our assumption where the paper gives no formula (docs/scenarios.md §3): a logistic in road x, y_ref(x) = C1 / (1 + exp(-k (x - x_0))),
with x_0 = x_start + x_c. It is a pure function of position, so ECU, analyser and report
reconstruct exactly the same reference from the parameters on the bus.
"""

import math

import numpy as np


def logistic_slope_for_c2(c2_mps2: float, speed_mps: float, amplitude_m: float) -> float:
    """Spatial slope k [1/m] for the paper's aggressiveness C2, read as the reference's peak
    lateral acceleration [m/s^2] at `speed_mps` (docs/scenarios.md §3): y''_max = C1 k^2 / (6 sqrt 3)."""
    if c2_mps2 <= 0 or speed_mps <= 0 or amplitude_m == 0:
        raise ValueError(f"C2, speed and amplitude must be positive, got {c2_mps2}, {speed_mps}, {amplitude_m}")
    return math.sqrt(6.0 * math.sqrt(3.0) * c2_mps2 / (speed_mps ** 2 * abs(amplitude_m)))


def lane_change_reference(x_m, vx_mps, amplitude_m: float, slope_per_m: float, x_inflection_m: float, xp=np):
    """y_ref [m], psi_ref [rad], r_ref [rad/s] at road positions x_m for longitudinal speed vx_mps.

    psi_ref = atan(dy/dx); r_ref = d psi_ref / dt = vx * y'' / (1 + y'^2)  (docs/scenarios.md §3).
    Works on scalars and numpy arrays; `xp` is the array namespace (the ECU also evaluates it
    on CasADi symbols to generate C, see ecu.online).
    """
    x = xp.asarray(x_m, dtype=float)
    z = xp.clip(slope_per_m * (x - x_inflection_m), -60.0, 60.0)
    sigma = 1.0 / (1.0 + xp.exp(-z))
    y = amplitude_m * sigma
    dy = amplitude_m * slope_per_m * sigma * (1.0 - sigma)
    d2y = amplitude_m * slope_per_m ** 2 * sigma * (1.0 - sigma) * (1.0 - 2.0 * sigma)
    psi = xp.arctan(dy)
    r = xp.asarray(vx_mps, dtype=float) * d2y / (1.0 + dy ** 2)
    return y, psi, r
