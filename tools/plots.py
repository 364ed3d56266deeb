"""PNG plots of `hil analyze` and the campaign report (matplotlib, Agg backend, no display).

Each function takes plain arrays, writes one PNG and returns its path. Figure numbers in
the titles refer to Chowdhri et al. 2021 (docs/README.md has the citation).
"""

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend choice)
import numpy as np  # noqa: E402

WHEEL_LABELS = ("FL", "FR", "RL", "RR")


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _mark(ax, t_trigger):
    if t_trigger is not None and math.isfinite(t_trigger):
        ax.axvline(t_trigger, color="0.6", lw=0.8, ls=":", label="trigger")


def tracking(path, t, y, y_ref, psi, psi_ref, r, r_ref, t_trigger=None) -> Path:
    """Fig. 6: lateral position, yaw angle and yaw rate against the reference."""
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    rows = ((y, y_ref, "lateral position y [m]", 1.0), (psi, psi_ref, "yaw angle psi [deg]", 180 / math.pi),
            (r, r_ref, "yaw rate r [deg/s]", 180 / math.pi))
    for ax, (v, ref, label, scale) in zip(axes, rows):
        ax.plot(t, np.asarray(ref) * scale, "k--", lw=1.2, label="reference")
        ax.plot(t, np.asarray(v) * scale, "C0", lw=1.2, label="vehicle")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        _mark(ax, t_trigger)
    axes[0].legend(loc="best")
    axes[0].set_title("Tracking (cf. paper Fig. 6)")
    axes[-1].set_xlabel("simulation time [s]")
    return _save(fig, path)


def path(path, x, y, yaw, y_ref, info, dtc_index=None, dtc_m=None, collision=False) -> Path:
    """The manoeuvre seen from above (road x-y): the SV's CG path, the
    reference, the lead vehicle, the lanes, and the SV's outline at the DTC instant (the pass of
    its right-front corner, or the first contact), annotated with the DTC (docs/kpis.md §3)."""
    from matplotlib.patches import Polygon, Rectangle

    from tools.kpi import footprint_corners
    x, y, yaw = (np.asarray(v, dtype=float) for v in (x, y, yaw))
    fig, ax = plt.subplots(figsize=(11, 4))
    lane_w = abs(info.ref_amplitude_m) or 3.5       # a one-lane change: the offset C1 is one lane width
    for k, yb in enumerate((info.lead_center_y_m - lane_w / 2, info.lead_center_y_m + lane_w / 2,
                            info.lead_center_y_m + 1.5 * lane_w)):
        ax.axhline(yb, color="0.75", lw=1.0, ls="-" if k != 1 else "--", label="lane boundaries" if k == 0 else None)
    ax.plot(x, np.asarray(y_ref, dtype=float), "k--", lw=1.0, label="reference y_ref")
    ax.plot(x, y, "C0", lw=1.4, label="SV centre of gravity")
    ax.add_patch(Rectangle((info.lead_rear_x_m, info.lead_center_y_m - info.lead_width_m / 2), info.lead_length_m,
                           info.lead_width_m, facecolor="0.5", edgecolor="k", alpha=0.6, label="lead vehicle"))
    ax.axvline(info.trigger_x_m, color="C2", lw=0.8, ls=":", label="trigger (CG x)")
    if dtc_index is not None and 0 <= int(dtc_index) < x.size:
        i = int(dtc_index)
        corners = footprint_corners(x[i], y[i], yaw[i])
        ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor="C3" if collision else "C1", lw=1.5,
                             label="SV outline at the DTC instant"))
        text = "collision" if collision else (f"DTC {dtc_m:.3f} m" if dtc_m is not None else "DTC n/a")
        ax.annotate(text, xy=(corners[1, 0], corners[1, 1]), xytext=(45, -22), textcoords="offset points",
                    arrowprops={"arrowstyle": "->", "color": "0.3"}, ha="left", fontsize=9)
    ax.set_xlim(min(float(x.min()), info.trigger_x_m) - 5, max(float(x.max()), info.lead_rear_x_m + info.lead_length_m) + 5)
    ax.set_xlabel("road x [m]")
    ax.set_ylabel("road y [m]")
    ax.set_title("path: SV against the lead vehicle (x and y not to the same scale)")
    ax.legend(loc="upper left", fontsize=8, ncol=3)
    ax.grid(True, alpha=0.3)
    return _save(fig, path)


def actuators(path, t_cmd, swa_cmd_deg, t_state, swa_act_deg, brake_cmd_nm, brake_act_nm, swa_limit_deg=None,
              brake_limits_nm=None, t_trigger=None) -> Path:
    """Fig. 7: steering-wheel angle and the four brake torques (command dashed, actual solid).
    brake_cmd_nm / brake_act_nm: sequences of 4 arrays (fl, fr, rl, rr) or None."""
    fig, axes = plt.subplots(5, 1, figsize=(8, 10), sharex=True)
    ax = axes[0]
    if t_cmd is not None and len(t_cmd):
        ax.plot(t_cmd, swa_cmd_deg, "C1--", lw=1.0, label="command")
    if t_state is not None and len(t_state):
        ax.plot(t_state, swa_act_deg, "C0", lw=1.2, label="actual")
    if swa_limit_deg:
        for s in (-1, 1):
            ax.axhline(s * swa_limit_deg, color="r", lw=0.8, ls="--", label="limit" if s > 0 else None)
    ax.set_ylabel("SWA [deg]")
    ax.set_title("Actuators (cf. paper Fig. 7)")
    for i, ax in enumerate(axes[1:]):
        if brake_cmd_nm is not None and t_cmd is not None and len(t_cmd):
            ax.plot(t_cmd, brake_cmd_nm[i], "C1--", lw=1.0, label="command")
        if brake_act_nm is not None and t_state is not None and len(t_state):
            ax.plot(t_state, brake_act_nm[i], "C0", lw=1.2, label="actual")
        if brake_limits_nm:
            ax.axhline(brake_limits_nm[i], color="r", lw=0.8, ls="--", label="limit")
        ax.set_ylabel(f"T_b {WHEEL_LABELS[i]} [N m]")
    for ax in axes:
        ax.grid(alpha=0.3)
        _mark(ax, t_trigger)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=7)
    axes[-1].set_xlabel("simulation time [s]")
    return _save(fig, path)


def gg_diagram(path, ax_mps2, ay_mps2, mu, g=9.81, source="bus") -> Path:
    """Fig. 12: g-g diagram with the mu*g circle of constraint (12)."""
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(ay_mps2, ax_mps2, "C0.", ms=2, label=f"measured ({source})")
    phi = np.linspace(0, 2 * math.pi, 361)
    ax.plot(mu * g * np.cos(phi), mu * g * np.sin(phi), "r--", lw=1.0, label=f"mu g, mu = {mu:.2f}")
    ax.set_xlabel("a_y [m/s^2]")
    ax.set_ylabel("a_x [m/s^2]")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
    ax.set_title("g-g diagram (cf. paper Fig. 12)")
    return _save(fig, path)


def kamm_circles(path, wheels: dict) -> Path:
    """Fig. 13: per wheel, Fx/(mu Fz) against Fy/(mu Fz) and the unit circle.
    wheels: {"fl": (fx, fy, fz, mu), ...}."""
    fig, axes = plt.subplots(2, 2, figsize=(8, 8))
    phi = np.linspace(0, 2 * math.pi, 361)
    for ax, (name, (fx, fy, fz, mu)) in zip(axes.flat, wheels.items()):
        cap = np.asarray(mu, dtype=float) * np.asarray(fz, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            ax.plot(np.asarray(fy) / cap, np.asarray(fx) / cap, "C0.", ms=2, label="tyre force / (mu Fz)")
        ax.plot(np.cos(phi), np.sin(phi), "r--", lw=1.0, label="Kamm circle")
        ax.set_xlim(-1.3, 1.3)
        ax.set_ylim(-1.3, 1.3)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_title(name.upper())
        ax.set_xlabel("F_y / (mu F_z)")
        ax.set_ylabel("F_x / (mu F_z)")
    axes.flat[0].legend(loc="lower left", fontsize=8)
    fig.suptitle("Kamm circles per wheel (cf. paper Fig. 13)")
    return _save(fig, path)


def solve_time(path, cycle, solve_ms, limit_ms=35.0, label=None) -> Path:
    """Fig. 11: solver time per ECU cycle against the real-time limit."""
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(cycle, solve_ms, "C0", lw=0.8, label=label or "solve time")
    ax.axhline(limit_ms, color="r", ls="--", lw=1.0, label=f"real-time limit {limit_ms:g} ms")
    ax.set_xlabel("ECU cycle")
    ax.set_ylabel("solve time [ms]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="best")
    ax.set_title("Computation time per call (cf. paper Fig. 11)")
    return _save(fig, path)


def period_histogram(path, periods_ms, nominal_ms=35.0) -> Path:
    """Histogram of the ECU command period (ECU_STEER_CMD to ECU_STEER_CMD)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    p = np.asarray(periods_ms, dtype=float)
    if p.size:
        ax.hist(p, bins=min(80, max(10, p.size // 5)), color="C0")
    ax.axvline(nominal_ms, color="r", ls="--", lw=1.0, label=f"nominal {nominal_ms:g} ms")
    ax.set_xlabel("command period [ms]")
    ax.set_ylabel("count")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title("ECU command period")
    return _save(fig, path)


def kpi_lines(path, series: dict, xlabel: str, ylabel: str, title: str, paper: dict | None = None,
              bar: bool = False) -> Path:
    """One KPI over a scenario parameter for several controllers.
    series: {controller: (xs, ys)} (NaN = failed run); paper: {label: (xs, ys)} drawn as black markers."""
    fig, ax = plt.subplots(figsize=(7, 4))
    names = list(series)
    if bar:
        xs_all = sorted({float(x) for xs, _ in series.values() for x in xs})
        width = 0.8 / max(len(names), 1)
        pos = {x: i for i, x in enumerate(xs_all)}
        for k, name in enumerate(names):
            xs, ys = series[name]
            ax.bar([pos[float(x)] + (k - (len(names) - 1) / 2) * width for x in xs], ys, width, label=name)
        ax.set_xticks(range(len(xs_all)), [f"{x:g}" for x in xs_all])
    else:
        for name in names:
            xs, ys = series[name]
            ax.plot(xs, ys, "o-", label=name)
    for label, (xs, ys) in (paper or {}).items():
        if bar:
            xs = [pos.get(float(x), np.nan) for x in xs]
        ax.plot(xs, ys, "kx", ms=8, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    return _save(fig, path)


def solve_time_bars(path, labels, p50, p99, mx, limit_ms=35.0) -> Path:
    """Solve-time p50 / p99 / max per run against the real-time limit."""
    fig, ax = plt.subplots(figsize=(max(7, 0.35 * len(labels) + 2), 4.5))
    x = np.arange(len(labels))
    ax.bar(x - 0.27, p50, 0.27, label="p50")
    ax.bar(x, p99, 0.27, label="p99")
    ax.bar(x + 0.27, mx, 0.27, label="max")
    ax.axhline(limit_ms, color="r", ls="--", lw=1.0, label=f"limit {limit_ms:g} ms")
    ax.set_xticks(x, labels, rotation=70, ha="right", fontsize=7)
    ax.set_ylabel("solve time [ms]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(loc="best")
    ax.set_title("Solve time per run")
    return _save(fig, path)


def solver_phases(path, series: dict, phases) -> Path:
    """hil solver-bench: per regime (back to back / 35 ms gaps), the distribution of each phase's
    time as box plots (whiskers 1-99 %)."""
    fig, axes = plt.subplots(1, len(series), figsize=(5 * len(series), 4), sharey=True, squeeze=False)
    for ax, (regime, times) in zip(axes[0], series.items()):
        ax.boxplot([times[p] for p in phases], whis=(1, 99), showfliers=True, flierprops={"ms": 2})
        ax.set_xticks(range(1, len(phases) + 1), phases)
        ax.set_title({"warm": "back to back", "cold": "35 ms between solves"}.get(regime, regime))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("time [ms]")
    fig.suptitle("solver phases (box: quartiles, whiskers: 1-99 %)")
    return _save(fig, path)


def timing_runs(results, targets: dict, path) -> Path:
    """`hil timing-bench`: per run, the tick->command latency p99, the period deviation p99 on the
    bus and the solve-time p99, with the targets as dashed lines."""
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    runs = np.arange(1, len(results) + 1)
    panels = (("latency_ms_p99", "latency tick -> command p99 [ms]"),
              ("period_ms_p99_dev", "command period |dev from 35 ms| p99, on the bus [ms]"),
              ("solve_ms_p99", "solve time p99 [ms]"))
    for ax, (name, label) in zip(axes, panels):
        ax.bar(runs, [r[name] for r in results], color="tab:blue")
        if name in targets:
            ax.axhline(targets[name], color="tab:red", ls="--", label=f"target {targets[name]}")
            ax.legend(loc="lower right")
        ax.set_xlabel("run")
        ax.set_title(label, fontsize=9)
        ax.set_xticks(runs)
    return _save(fig, path)
