"""The published numbers of Chowdhri et al. 2021 as data (the paper's Sec. 7), for the report.

Units as in the paper: M_p, RMS in percent, T_s / T_r in s, DTC / D_off in m, wind in
km/h, a_y,max in m/s^2. The paper's RMS percentages have an unknown denominator
(docs/kpis.md §2); ours are RMS / max|ref| * 100, so those columns are not like for like.
"""

CONTROLLERS = ("planar", "nl-bicycle", "lin-bicycle")
CONTROLLER_LABELS = {"planar": "integrated NMPC (planar)", "nl-bicycle": "nonlinear bicycle MPC",
                     "lin-bicycle": "linear MPC"}

# §7.1: nominal case, 90 km/h, mu = 0.9 (text around Fig. 6). None = not stated.
NOMINAL = {
    "planar": {"overshoot_pct": 1.34, "y_rms_pct": 7.39, "dtc_m": 0.41},
    "nl-bicycle": {"overshoot_pct": None, "y_rms_pct": 11.25, "dtc_m": 0.26},
    "lin-bicycle": {"overshoot_pct": 33.0, "y_rms_pct": None, "dtc_m": None},   # "about 33 %"
}
NOMINAL_SPEED_KMH = 90.0
NOMINAL_MU = 0.9

# §7.2 Table 6: Set 3, lateral wind, proposed NMPC.
TABLE6_COLUMNS = ("wind_kmh", "overshoot_pct", "settling_s", "rise_s", "y_rms_pct", "psi_rms_pct", "r_rms_pct",
                  "dtc_m", "d_off_m")
TABLE6 = (
    (0, 1.34, 3.10, 0.53, 5.71, 55.24, 387.90, 0.41, 0.00),
    (10, 0.29, 7.34, 0.54, 6.12, 54.70, 386.41, 0.39, 0.01),
    (30, 0.08, 7.72, 0.58, 7.75, 53.94, 384.16, 0.35, 0.04),
    (50, 0.18, 7.83, 0.64, 11.22, 53.45, 394.12, 0.26, 0.08),
    (70, 0.11, 8.06, 1.95, 15.21, 56.21, 411.01, 0.18, 0.12),
)

# §7.3 Table 7: Set 4, aggressiveness C2, proposed NMPC.
TABLE7_COLUMNS = ("c2", "overshoot_pct", "settling_s", "rise_s", "y_rms_pct", "psi_rms_pct", "r_rms_pct",
                  "ay_max_mps2")
TABLE7 = (
    (5.0, 1.34, 3.10, 0.53, 7.37, 71.30, 500.64, 5.83),
    (4.0, 2.25, 3.11, 0.66, 6.46, 72.92, 389.33, 4.78),
    (3.0, 2.78, 3.47, 0.77, 6.38, 56.82, 252.89, 3.18),
    (2.0, 2.12, 4.04, 0.89, 4.69, 33.58, 121.79, 2.22),
    (1.0, 0.00, 5.01, 1.18, 2.44, 13.48, 36.04, 1.23),
    (0.5, 0.00, 5.75, 1.49, 1.37, 6.52, 12.20, 0.77),
)

# §7.4 scenario sets.
SET1_SPEEDS_KMH = (75, 80, 85, 90, 95, 100)
SET2_MUS = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
SET3_WINDS_KMH = (0, 10, 30, 50, 70)
SET4_C2 = (5.0, 4.0, 3.0, 2.0, 1.0, 0.5)

# §7.1: what Figs. 8 and 9 show (no per-case numbers are published). Each claim has an id the
# report checks against our runs.
FIG8_9_CLAIMS = (
    ("nmpc_highest_dtc", "The integrated NMPC has the highest DTC in every case (Sets 1 and 2)."),
    ("benchmarks_collide_100", "Both bicycle-model benchmarks reach DTC = 0 (collision) at 100 km/h; the NMPC "
                               "avoids the collision."),
    ("linear_dtc_above_nl", "The linear MPC has a slightly higher DTC than the nonlinear bicycle MPC, but much more "
                            "overshoot."),
    ("nmpc_overshoot_small", "The NMPC overshoot is close to zero."),
)

# §7.5 / §7.6 qualitative results.
QUALITATIVE = (
    "Fig. 11: the solve time per call stays under the real-time limit (35 ms) in every scenario; it rises when the "
    "reference changes and as more constraints become active.",
    "Figs. 12/13: at 90 km/h and mu = 0.9 the g-g diagram and the Kamm circles stay inside their limits; lateral "
    "force ratios come close to the limit.",
    "Table 6: the collision is avoided up to 70 km/h of wind; the largest end offset is 0.12 m.",
)


def table6_row(wind_kmh: float) -> dict | None:
    for row in TABLE6:
        if abs(row[0] - wind_kmh) < 1e-6:
            return dict(zip(TABLE6_COLUMNS, row))
    return None


def table7_row(c2: float) -> dict | None:
    for row in TABLE7:
        if abs(row[0] - c2) < 1e-6:
            return dict(zip(TABLE7_COLUMNS, row))
    return None
