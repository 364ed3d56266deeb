"""PNG plots of a long run: the per-minute health series (a drift shows as a trend) and the
KPIs of a track's manoeuvres over the run and as distributions (tools/plots.py style)."""

import numpy as np

from tools.plots import _save, plt

HEALTH_PANELS = (   # (key, label, unit)
    ("deadline_misses", "deadline misses", "per min"),
    ("period_ms_p99_dev", "command period p99 |dev|", "ms"),
    ("latency_ms_p99", "latency p99", "ms"),
    ("solve_ms_p99", "solve time p99", "ms"),
    ("rss_mb", "ECU resident memory", "MB"),
    ("cpu_s", "ECU CPU time", "s per min"),
    ("rx_queue_bytes_max", "bus rx queue (max)", "bytes"),
    ("tx_queue_bytes_max", "bus tx queue (max)", "bytes"),
    ("host_steal_ms", "host steal (VM, all vCPUs)", "ms per min"),
)


def health(path, rows: list, title: str = "per-minute health"):
    """One panel per series against the minute of the run; partial minutes hollow."""
    fig, axes = plt.subplots(5, 2, figsize=(11, 11), sharex=True)
    for ax in axes.flat[len(HEALTH_PANELS):]:
        ax.set_visible(False)
    minutes = np.array([r["minute"] for r in rows], dtype=float)
    partial = np.array([bool(r.get("partial")) for r in rows])
    for ax, (key, label, unit) in zip(axes.flat, HEALTH_PANELS):
        v = np.array([np.nan if r.get(key) is None else r[key] for r in rows], dtype=float)
        if np.isfinite(v).any():
            ax.plot(minutes[~partial], v[~partial], "o-", ms=3, lw=1)
            ax.plot(minutes[partial], v[partial], "o", mfc="none", ms=4, color="C0")
            if np.isfinite(v[~partial]).sum() >= 3:           # least-squares trend over the full minutes
                ok = ~partial & np.isfinite(v)
                slope, icpt = np.polyfit(minutes[ok], v[ok], 1)
                ax.plot(minutes[ok], slope * minutes[ok] + icpt, "--", color="C3", lw=0.8, label=f"trend {slope:+.3g}/min")
                ax.legend(fontsize=7, loc="best")
        else:
            ax.text(0.5, 0.5, "not recorded", ha="center", va="center", transform=ax.transAxes, color="0.5")
        ax.set_ylabel(f"{label}\n[{unit}]", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(HEALTH_PANELS) - 2:len(HEALTH_PANELS)]:
        ax.set_xlabel("minute of the run")
        ax.xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(title)
    return _save(fig, path)


def manoeuvres(path, rows: list):
    """DTC and overshoot per manoeuvre over the run, and their histograms."""
    done = [r for r in rows if r["complete"]]
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), gridspec_kw={"width_ratios": (3, 1)})
    for row_axes, key, label in ((axes[0], "dtc_m", "DTC [m]"), (axes[1], "overshoot_pct", "overshoot [%]")):
        for direction, marker in (("left", "^"), ("right", "v")):
            sel = [r for r in done if r["direction"] == direction and r[key] is not None]
            row_axes[0].plot([r["index"] for r in sel], [r[key] for r in sel], marker, ms=4, ls="none", label=direction)
        hits = [r for r in done if r["collision"]]
        if hits and key == "dtc_m":
            row_axes[0].plot([r["index"] for r in hits], [0.0] * len(hits), "x", color="C3", label="collision")
        values = [r[key] for r in done if r[key] is not None]
        if values:
            row_axes[1].hist(values, bins=min(30, max(5, len(values) // 5)), orientation="horizontal", color="0.5")
        row_axes[0].set_ylabel(label)
        row_axes[0].grid(alpha=0.3)
        row_axes[1].set_xlabel("manoeuvres")
        row_axes[0].legend(fontsize=7)
    axes[1][0].set_xlabel("manoeuvre")
    fig.suptitle(f"track: {len(done)} manoeuvres, {sum(r['collision'] for r in done)} collisions")
    return _save(fig, path)
