"""Control KPIs as pure functions on numpy arrays (no I/O): step response, RMS tracking
errors, distance to collision (DTC), footprint overlap, g-g and Kamm-circle utilisation.

Conventions (docs/kpis.md §2 assumptions, MATLAB `stepinfo` defaults):

- step response of the lateral position y(t) from the lane-change trigger on;
  A = y_final - y_initial;
- overshoot M_p = max(0, max(s (y - y_final))) / |A| * 100, s = sign(A);
- rise time T_r: first time y reaches y_initial + 0.9 A minus first time it reaches
  y_initial + 0.1 A (linear interpolation between samples);
- settling time T_s: from t[0] until |y - y_final| stays within 2 % of |A| for good;
- RMS = sqrt(mean(e^2)); NRMSE = RMS / max|ref| * 100 (percent).

Brake use after the lane change (`brake_after`): the peak brake torque of any wheel from the
settling instant (trigger sample + T_s) to the end of the trace.

DTC geometry (paper Fig. 5, docs/scenarios.md §2): the lateral distance between the lead
vehicle's left-rear corner and the SV's right-front corner at the instant the SV's
right-front corner reaches the lead's rear (x); any overlap of the SV footprint
(rectangle oriented with the yaw angle) with the lead's rectangle is a collision and
then DTC = 0.
"""

import math
from dataclasses import dataclass

import numpy as np

# --- SV footprint: docs/scenarios.md §2 [ASSUMPTION] (Corolla/Prius class) ------------------------
SV_WIDTH_M = 1.80          # Corolla E210 / Prius are 1.76-1.78 m wide without mirrors
SV_CG_TO_FRONT_M = 1.95    # l_f (1.05 m) + 0.9 m front overhang
SV_CG_TO_REAR_M = 2.65     # 4.6 m overall length - 1.95 m

# --- wheel lock (hil analyze): slip s = 1 - omega r / v_x beyond WHEEL_LOCK_SLIP for at least
# WHEEL_LOCK_MIN_S, counted only above WHEEL_LOCK_MIN_SPEED_MPS (near standstill slip is undefined)
WHEEL_RADIUS_M = 0.31      # the sedan's rolling radius (plant sedan.toml, ECU vehicle.toml)
WHEEL_LOCK_SLIP = 0.5      # past the tyre's peak (kappa ~ 0.1-0.15) by far: the wheel is sliding
WHEEL_LOCK_MIN_S = 0.05    # longer than an ABS cycle's momentary dip
WHEEL_LOCK_MIN_SPEED_MPS = 2.0

# --- step-response conventions (docs/kpis.md §2 [ASSUMPTION]) ---------------------------------
SETTLING_BAND = 0.02       # 2 % of the step amplitude
RISE_LOW, RISE_HIGH = 0.10, 0.90


@dataclass(frozen=True)
class Footprint:
    """A vehicle rectangle relative to its reference point (CG for the SV)."""
    front_m: float = SV_CG_TO_FRONT_M
    rear_m: float = SV_CG_TO_REAR_M
    width_m: float = SV_WIDTH_M


SV_FOOTPRINT = Footprint()


# --------------------------------------------------------------------------------------------
# step response

def _first_crossing(t: np.ndarray, s: np.ndarray, level: float):
    """First time the (sign-normalised) signal s reaches `level`, interpolated; None if never."""
    idx = np.flatnonzero(s >= level)
    if idx.size == 0:
        return None
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    s0, s1 = s[i - 1], s[i]
    frac = (level - s0) / (s1 - s0) if s1 != s0 else 1.0
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def step_response_kpis(t, y, y_final: float, y_initial: float | None = None,
                       settling_band: float = SETTLING_BAND, rise_limits=(RISE_LOW, RISE_HIGH)) -> dict:
    """Overshoot [%], rise time [s], settling time [s] (from t[0]) and peak of a step response.

    `y_final` is the value the step settles to (MATLAB stepinfo: the response's final value;
    pass the reference's final value to measure against the target instead). `y_initial`
    defaults to y[0]. Values that do not exist (never reaches 90 %, never settles, zero
    amplitude) are None.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    out = {"overshoot_pct": None, "rise_s": None, "settling_s": None, "peak_time_s": None, "peak": None,
           "y_initial": None, "y_final": float(y_final), "amplitude": None}
    if t.size < 2 or t.size != y.size:
        return out
    y0 = float(y[0]) if y_initial is None else float(y_initial)
    amp = float(y_final) - y0
    out["y_initial"], out["amplitude"] = y0, amp
    if abs(amp) < 1e-12:
        return out
    sign = 1.0 if amp > 0 else -1.0
    s = sign * (y - y0) / abs(amp)                 # normalised: 0 at start, 1 at the final value
    k_peak = int(np.argmax(s))
    out["peak"], out["peak_time_s"] = float(y[k_peak]), float(t[k_peak] - t[0])
    out["overshoot_pct"] = max(0.0, float(s[k_peak]) - 1.0) * 100.0
    lo, hi = rise_limits
    t_lo, t_hi = _first_crossing(t, s, lo), _first_crossing(t, s, hi)
    if t_lo is not None and t_hi is not None:
        out["rise_s"] = t_hi - t_lo
    err = np.abs(s - 1.0)                          # |y - y_final| / |A|
    outside = np.flatnonzero(err > settling_band)
    if outside.size == 0:
        out["settling_s"] = 0.0
    elif outside[-1] < t.size - 1:
        j = int(outside[-1])
        e0, e1 = err[j], err[j + 1]
        frac = (e0 - settling_band) / (e0 - e1) if e0 != e1 else 1.0
        out["settling_s"] = float(t[j] + frac * (t[j + 1] - t[j]) - t[0])
    return out


# --------------------------------------------------------------------------------------------
# tracking errors

def rms(error) -> float:
    e = np.asarray(error, dtype=float)
    return float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan


def nrmse_pct(signal, reference) -> float:
    """RMS(signal - reference) / max|reference| * 100 (NaN for an all-zero reference)."""
    x, r = np.asarray(signal, dtype=float), np.asarray(reference, dtype=float)
    if r.size == 0:
        return math.nan
    scale = float(np.max(np.abs(r)))
    return rms(x - r) / scale * 100.0 if scale > 0 else math.nan


def wrap_angle(a):
    """Wrap to (-pi, pi]."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


# --------------------------------------------------------------------------------------------
# footprints, collision, DTC

def footprint_corners(x, y, yaw, fp: Footprint = SV_FOOTPRINT) -> np.ndarray:
    """Corners (..., 4, 2) in order front-left, front-right, rear-right, rear-left."""
    x, y, yaw = (np.asarray(v, dtype=float) for v in (x, y, yaw))
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    lx = np.array([fp.front_m, fp.front_m, -fp.rear_m, -fp.rear_m])
    ly = np.array([fp.width_m / 2, -fp.width_m / 2, -fp.width_m / 2, fp.width_m / 2])
    cx = x[..., None] + c * lx - s * ly
    cy = y[..., None] + s * lx + c * ly
    return np.stack([cx, cy], axis=-1)


def lead_corners(rear_x: float, center_y: float, length: float, width: float) -> np.ndarray:
    """Axis-aligned (stationary, yaw 0) lead rectangle, same corner order as footprint_corners."""
    fx, rx = rear_x + length, rear_x
    ly, ry = center_y + width / 2, center_y - width / 2
    return np.array([[fx, ly], [fx, ry], [rx, ry], [rx, ly]], dtype=float)


def rectangles_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of rectangles a (..., 4, 2) and b (..., 4, 2); True where they overlap
    with positive area (touching is not a collision)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    a, b = np.broadcast_arrays(a, b)
    overlap = np.ones(a.shape[:-2], dtype=bool)
    for rect in (a, b):
        for k in (0, 1):                          # the two edge directions of each rectangle
            edge = rect[..., k + 1, :] - rect[..., k, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)
            pa = np.einsum("...ij,...j->...i", a, axis)
            pb = np.einsum("...ij,...j->...i", b, axis)
            separated = (pa.max(-1) <= pb.min(-1)) | (pb.max(-1) <= pa.min(-1))
            overlap &= ~separated
    return overlap


def _densify(x, y, yaw, step_m: float):
    """Linear interpolation of the pose so that consecutive points are <= step_m apart."""
    if x.size < 2:
        return x, y, yaw
    d = np.hypot(np.diff(x), np.diff(y))
    n = np.maximum(1, np.ceil(d / step_m)).astype(int)
    u = np.concatenate([i + np.arange(k) / k for i, k in enumerate(n)] + [np.array([x.size - 1.0])])
    idx = np.arange(x.size, dtype=float)
    return np.interp(u, idx, x), np.interp(u, idx, y), np.interp(u, idx, yaw)


def distance_to_collision(x, y, yaw, lead_rear_x: float, lead_center_y: float, lead_length: float,
                          lead_width: float, sv: Footprint = SV_FOOTPRINT, step_m: float = 0.02) -> dict:
    """DTC of a SV pose series (CG x, y [m], yaw [rad]) against a stationary lead rectangle.

    Returns dtc_m (None when the SV's right-front corner never reaches the lead's rear, or
    already was past it at the first sample), collision (any footprint overlap, checked on
    the pose interpolated to `step_m` spacing), the raw lateral distance at the pass, and the
    index of the first colliding sample. DTC = 0 on a collision. Without a collision DTC is
    the signed distance (negative only if the SV passes the lead on its right side).
    """
    x, y, yaw = (np.asarray(v, dtype=float) for v in (x, y, yaw))
    yaw = np.unwrap(yaw) if yaw.size else yaw
    out = {"dtc_m": None, "collision": False, "dtc_raw_m": None, "pass_index": None, "first_collision_index": None,
           "passed": False}
    if x.size == 0:
        return out
    lead = lead_corners(lead_rear_x, lead_center_y, lead_length, lead_width)
    # collision: only poses whose footprint can reach the lead need the dense check
    reach = sv.front_m + sv.rear_m + sv.width_m
    near = np.flatnonzero((x > lead_rear_x - reach) & (x < lead_rear_x + lead_length + reach))
    if near.size:
        i0, i1 = max(int(near[0]) - 1, 0), min(int(near[-1]) + 2, x.size)
        xd, yd, yawd = _densify(x[i0:i1], y[i0:i1], yaw[i0:i1], step_m)
        hits = rectangles_overlap(footprint_corners(xd, yd, yawd, sv), lead[None, :, :])
        if hits.any():
            out["collision"] = True
            coarse = rectangles_overlap(footprint_corners(x[i0:i1], y[i0:i1], yaw[i0:i1], sv), lead[None, :, :])
            first = np.flatnonzero(coarse)
            out["first_collision_index"] = int(i0 + first[0]) if first.size else i0
    # the pass: right-front corner reaches the lead's rear x
    rf = footprint_corners(x, y, yaw, sv)[:, 1, :]
    ahead = np.flatnonzero(rf[:, 0] >= lead_rear_x)
    if ahead.size and ahead[0] > 0:
        i = int(ahead[0])
        x0, x1 = rf[i - 1, 0], rf[i, 0]
        frac = (lead_rear_x - x0) / (x1 - x0) if x1 != x0 else 1.0
        y_rf = rf[i - 1, 1] + frac * (rf[i, 1] - rf[i - 1, 1])
        out["dtc_raw_m"] = float(y_rf - (lead_center_y + lead_width / 2))
        out["pass_index"] = i
        out["passed"] = True
        out["dtc_m"] = 0.0 if out["collision"] else out["dtc_raw_m"]
    elif out["collision"]:
        out["dtc_m"] = 0.0
    return out


# --------------------------------------------------------------------------------------------
# wheel lock

def wheel_lock(t, vx, wheel_speed, radius_m: float = WHEEL_RADIUS_M, slip_limit: float = WHEEL_LOCK_SLIP,
               min_s: float = WHEEL_LOCK_MIN_S, min_speed_mps: float = WHEEL_LOCK_MIN_SPEED_MPS) -> dict:
    """Wheel-lock events per wheel column of wheel_speed (n, 4) [rad/s]: runs of samples with slip
    1 - omega r / vx > slip_limit at vx > min_speed lasting >= min_s. Returns events, the total
    locked time [s] per wheel and the max slip seen (body vx stands in for the wheel's own speed:
    the yaw-rate term is < 2 % of it in these manoeuvres)."""
    t, vx = np.asarray(t, dtype=float), np.asarray(vx, dtype=float)
    w = np.asarray(wheel_speed, dtype=float).reshape(t.size, -1)
    moving = vx > min_speed_mps
    with np.errstate(divide="ignore", invalid="ignore"):
        slip = np.where(moving[:, None], 1.0 - w * radius_m / np.where(moving, vx, 1.0)[:, None], 0.0)
    events, locked_s = [], []
    for j in range(w.shape[1]):
        on = np.concatenate([[False], slip[:, j] > slip_limit, [False]])
        edges = np.flatnonzero(np.diff(on.astype(int)))
        total = 0.0
        n = 0
        for a, b in zip(edges[::2], edges[1::2]):      # samples a .. b-1 are beyond the limit
            dur = float(t[b - 1] - t[a]) + (float(t[1] - t[0]) if t.size > 1 else 0.0)
            if dur >= min_s:
                n += 1
                total += dur
        events.append(n)
        locked_s.append(total)
    return {"events": events, "locked_s": locked_s, "slip_max": [float(v) for v in slip.max(axis=0)] if t.size else [],
            "total_events": int(sum(events))}


# --------------------------------------------------------------------------------------------
# brake use after the manoeuvre

def brake_after(t, brake_torque, t_from) -> dict:
    """Brake torque from t_from on, of brake_torque (n, 4) [N m] sampled at t [s] (per wheel fl, fr,
    rl, rr): the peak over all wheels, its wheel and its time after t_from, the largest torque of
    the last sample, and the peak left-right difference (fl + rl) - (fr + rr), the part that
    makes a yaw moment. All None when t_from is None (never settled) or after the last sample."""
    t = np.asarray(t, dtype=float)
    tb = np.abs(np.asarray(brake_torque, dtype=float).reshape(t.size, -1))
    out = {"peak_nm": None, "peak_wheel": None, "peak_after_s": None, "end_nm": None, "differential_peak_nm": None,
           "differential_end_nm": None, "samples": 0}
    if t_from is None or t.size == 0:
        return out
    k = np.flatnonzero(t >= t_from)
    if k.size == 0:
        return out
    w = tb[k]
    i, j = np.unravel_index(int(np.argmax(w)), w.shape)
    diff = np.abs(w[:, 0] + w[:, 2] - w[:, 1] - w[:, 3]) if w.shape[1] == 4 else np.zeros(k.size)
    out.update(peak_nm=float(w[i, j]), peak_wheel=int(j), peak_after_s=float(t[k[i]] - t_from),
               end_nm=float(w[-1].max()), differential_peak_nm=float(diff.max()),
               differential_end_nm=float(diff[-1]), samples=int(k.size))
    return out


# --------------------------------------------------------------------------------------------
# friction use

def gg_utilisation(ax, ay, mu, g: float = 9.81) -> np.ndarray:
    """sqrt(ax^2 + ay^2) / (mu g): constraint (12) as a ratio (1 = on the friction limit)."""
    ax, ay = np.asarray(ax, dtype=float), np.asarray(ay, dtype=float)
    return np.hypot(ax, ay) / (np.asarray(mu, dtype=float) * g)


def kamm_utilisation(fx, fy, fz, mu) -> np.ndarray:
    """sqrt(Fx^2 + Fy^2) / (mu Fz) per sample: constraint (17) as a ratio. A lifted wheel
    (Fz <= 0) with any force is inf, without force 0."""
    fx, fy, fz = (np.asarray(v, dtype=float) for v in (fx, fy, fz))
    force = np.hypot(fx, fy)
    cap = np.asarray(mu, dtype=float) * fz
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(cap > 0, force / np.where(cap > 0, cap, 1.0), np.where(force > 0, np.inf, 0.0))
    return u


def utilisation_summary(u) -> dict:
    """max, p99 and the number of samples above 1 of a utilisation series."""
    u = np.asarray(u, dtype=float)
    u = u[~np.isnan(u)]
    if u.size == 0:
        return {"max": None, "p99": None, "samples_over": 0, "samples": 0}
    finite = u[np.isfinite(u)]
    return {"max": float(np.max(u)), "p99": float(np.percentile(finite, 99)) if finite.size else None,
            "samples_over": int(np.sum(u > 1.0)), "samples": int(u.size)}


def sideslip(vx, vy) -> np.ndarray:
    """beta = atan(vy / vx) [rad] (vx > 0 in every scenario)."""
    return np.arctan2(np.asarray(vy, dtype=float), np.asarray(vx, dtype=float))


def rate(t, v) -> np.ndarray:
    """dv/dt by central differences on a possibly non-uniform grid."""
    t, v = np.asarray(t, dtype=float), np.asarray(v, dtype=float)
    if t.size < 2:
        return np.zeros_like(v)
    return np.gradient(v, t)
