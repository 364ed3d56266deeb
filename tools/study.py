"""Shared parts of `hil sweep`, `hil montecarlo` and `hil limits`: reading their SPEC.toml
with one-line errors, statistics (Wilson 95 % interval), plots and report pieces."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

Z95 = 1.959963984540054     # two-sided 95 % normal quantile
WORST_RUNS_KEPT = 5         # per controller: the lowest-DTC runs keep their traces


class SpecError(ValueError):
    """A study SPEC.toml that cannot be used; the message says what to fix."""


def load_spec(path, known: set[str]) -> dict:
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"spec file {str(path)!r} not found; give an existing .toml path (examples in tools/specs/)")
    try:
        with open(path, "rb") as fh:
            spec = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path.name}: not valid TOML ({str(exc).splitlines()[0]}); fix the syntax") from None
    unknown = sorted(set(spec) - known)
    if unknown:
        raise SpecError(f"{path.name}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(known))}")
    return spec


def controllers_of(spec: dict, name: str) -> tuple[str, ...]:
    from ecu.controller import CONTROLLERS
    ctrls = spec.get("controllers", ["planar", "nl-bicycle", "lin-bicycle"])
    if not isinstance(ctrls, list) or not ctrls or any(c not in CONTROLLERS for c in ctrls):
        raise SpecError(f"{name}: controllers = {ctrls!r}; give a list from {', '.join(CONTROLLERS)}")
    return tuple(ctrls)


def wilson_interval(k: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion k/n (sensible at k = 0 or n)."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    centre = (p + Z95 ** 2 / (2 * n)) / (1 + Z95 ** 2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95 ** 2 / (4 * n * n)) / (1 + Z95 ** 2 / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def worst_runs(results: list, per_controller: int = WORST_RUNS_KEPT) -> list:
    """The failed runs and, per controller, the ok runs with the smallest DTC."""
    out = [r for r in results if not r.get("ok")]
    for ctrl in sorted({r["controller"] for r in results}):
        ok = [r for r in results if r.get("ok") and r["controller"] == ctrl and r.get("dtc_m") is not None]
        out += sorted(ok, key=lambda r: r["dtc_m"])[:per_controller]
    return out


def worst_runs_md(results: list, out_dir: Path) -> list[str]:
    lines = ["## Worst runs (traces kept)", "", "| run | controller | ok | collision | DTC [m] | trace | error |",
             "|---|---|---|---|---|---|---|"]
    for r in worst_runs(results):
        trace = Path(r.get("run_dir") or "") / "trace.log"
        link = f"[trace]({trace.relative_to(out_dir.resolve())})" if r.get("run_dir") and trace.exists() else "–"
        dtc = f"{r['dtc_m']:.3f}" if isinstance(r.get("dtc_m"), (int, float)) else "–"
        err = str(r.get("error") or "").replace("|", "/")[:120]
        lines.append(f"| {r['scenario']} | {r['controller']} | {r.get('ok')} | {r.get('collision')} | {dtc} | {link} | {err} |")
    return lines + [""]


def histogram_png(values_by_controller: dict, xlabel: str, path: Path, title: str) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    finite = [v for vals in values_by_controller.values() for v in vals if np.isfinite(v)]
    bins = np.linspace(min(finite), max(finite), 30) if finite and min(finite) < max(finite) else 10
    for ctrl, vals in values_by_controller.items():
        ax.hist([v for v in vals if np.isfinite(v)], bins=bins, alpha=0.5, label=f"{ctrl} (n={len(vals)})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("runs")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def heatmap_png(grid: np.ndarray, xs, ys, xlabel: str, ylabel: str, cbar: str, path: Path, title: str,
                cmap: str = "viridis", centred: bool = False) -> Path:
    """grid[i, j] at (xs[j], ys[i]); NaN cells are grey; every cell is labelled with its value."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(1.0 + 0.9 * len(xs), 1.2 + 0.6 * len(ys)))
    masked = np.ma.masked_invalid(grid)
    kw = {}
    if centred and np.isfinite(grid).any():
        lim = float(np.nanmax(np.abs(grid))) or 1.0
        kw = dict(vmin=-lim, vmax=lim)
    cm = matplotlib.colormaps[cmap].copy()
    cm.set_bad("lightgrey")
    im = ax.imshow(masked, origin="lower", aspect="auto", cmap=cm, **kw)
    ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
    ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
    for i in range(len(ys)):
        for j in range(len(xs)):
            v = grid[i, j]
            ax.text(j, i, "–" if not np.isfinite(v) else f"{v:.2f}", ha="center", va="center", fontsize=7)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    fig.colorbar(im, ax=ax, label=cbar)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
