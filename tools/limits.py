"""`hil limits -o DIR`: the avoidance-limit map. For each controller, speed and μ, the smallest
trigger gap at which the car still avoids the stationary lead, found by bisection to 0.25 m.

The reference scales with the gap the way `ref_slope = "from_c2"` does: the file keeps the
nominal 30 m gap and 26 m inflection distance and C2 is chosen so that the loader's scaling
k_nominal / k gives the wanted gap, so the whole lane change (gap, x_c, 1/k) shrinks with
the gap and a perfect tracker always clears the lead. C2 = 5 (30 / gap)^2, because k ~ sqrt(C2).
The DBC's c2 signal bounds the smallest gap it can carry (21 m at c2 <= 10.23); a cell that
still avoids the lead there is reported as "<= that gap" (censored).

Each cell's bisection is its own chain of Dask futures: a step is submitted when the one it
depends on has finished, all cells at once (no fixed grid). Runs end shortly after the car
has passed the lead, which is all the collision KPI needs.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from dbc.limits import ECU_CYCLE_S

SPEEDS_KPH = (60.0, 70.0, 80.0, 90.0, 100.0, 110.0, 120.0)
MUS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
GAP_TOL_M = 0.25
GAP_MAX_M = 60.0
NOMINAL_GAP_M = 30.0
NOMINAL_C2 = 5.0
FALLBACK_SHARE = 0.5          # a run whose ECU fell back on more cycles than this is flagged in the map
AFTER_LEAD_S = 1.0            # simulated time after the car's front reaches the lead's far end


def c2_for_gap(gap_m: float) -> float:
    return NOMINAL_C2 * (NOMINAL_GAP_M / gap_m) ** 2


def smallest_gap_m() -> float:
    """The smallest gap the DBC's c2 signal can carry (rounded up to a centimetre)."""
    import cantools

    from dbc import DBC_PATH
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    c2_max = next(s.maximum for m in db.messages for s in m.signals if s.name == "c2")
    return math.ceil(NOMINAL_GAP_M * math.sqrt(NOMINAL_C2 / c2_max) * 100) / 100


def _run_name(speed_kph: float, mu: float, gap_m: float) -> str:
    return f"lim_v{speed_kph:g}_mu{mu:g}_g{gap_m:.4f}"


def _cell_of(name: str) -> tuple[float, float]:
    """(speed_kph, mu) back from a limit run's name."""
    v, mu, _ = name.removeprefix("lim_").split("_")
    return float(v[1:]), float(mu[2:])


def cell_spec(controller: str, speed_kph: float, mu: float, gap_m: float) -> dict:
    from plant.params import load_vehicle_params
    from tools.runspec import make_spec, scenario_keys
    keys = scenario_keys("nominal")
    p = load_vehicle_params()
    v = speed_kph / 3.6
    travel = gap_m + keys["lead_length_m"] + p.body_length_m
    duration = keys["lead_in_s"] + travel / v + AFTER_LEAD_S
    over = {"speed_kph": speed_kph, "mu": mu, "ref_slope": "from_c2", "c2": round(c2_for_gap(gap_m), 6),
            "trigger_gap_m": NOMINAL_GAP_M, "ref_inflection_after_trigger_m": keys["ref_inflection_after_trigger_m"],
            "set": 0, "duration_s": round(duration, 3)}
    return make_spec(keys, controller, scenario_overrides=over, name=_run_name(speed_kph, mu, gap_m))


class Bisection:
    """One cell's search: `next_gaps()` says what to run, `feed(gap, avoided)` takes answers."""

    def __init__(self, lo: float, hi: float, tol: float = GAP_TOL_M):
        self.lo, self.hi, self.tol = lo, hi, tol
        self.avoid_lo = self.avoid_hi = None      # the ends' answers
        self.result = None                        # (min_gap_m or None, censored)
        self.pending = set()

    def next_gaps(self) -> list[float]:
        if self.result is not None or self.pending:
            return []
        if self.avoid_hi is None and self.avoid_lo is None:
            gaps = [self.hi, self.lo]
        else:
            gaps = [round((self.lo + self.hi) / 2, 4)]
        self.pending.update(gaps)
        return gaps

    def feed(self, gap: float, avoided: bool) -> None:
        self.pending.discard(gap)
        if gap == self.hi and self.avoid_hi is None:
            self.avoid_hi = avoided
        elif gap == self.lo and self.avoid_lo is None:
            self.avoid_lo = avoided
        elif avoided:
            self.hi = gap
        else:
            self.lo = gap
        if self.pending:
            return
        if self.avoid_hi is False:
            self.result = (None, False)            # collides even at the largest gap
        elif self.avoid_lo is True:
            self.result = (self.lo, True)          # avoids at the smallest carried gap: <= lo
        elif self.hi - self.lo <= self.tol:
            self.result = (self.hi, False)


def run_limits(out: Path, controllers, speeds, mus, workers=None, scheduler=None, gap_max=GAP_MAX_M):
    from distributed import as_completed
    from tqdm import tqdm

    from tools.engine import Engine
    from tools.runspec import run_name, run_spec, spec_hash
    from tools.table import TABLE_NAME, ResultsTable
    (out / "runs").mkdir(parents=True, exist_ok=True)
    table = ResultsTable(out / TABLE_NAME)
    gap_min = smallest_gap_m()
    cells = {(c, v, m): Bisection(gap_min, gap_max) for c in controllers for v in speeds for m in mus}
    results, t0 = [], time.monotonic()
    with Engine(workers=workers, scheduler=scheduler, controllers=controllers) as engine:
        n_workers = engine.n_workers
        pool = as_completed()
        owner = {}
        bar = tqdm(total=len(cells), desc="limits", unit="cell", file=sys.stderr)

        def advance(cell):
            for gap in cells[cell].next_gaps():
                spec = cell_spec(cell[0], cell[1], cell[2], gap)
                previous = table.done(spec_hash(spec))
                if previous is not None:                 # resumed: the answer is in the table
                    take(cell, gap, spec, previous)
                    continue
                future = engine.submit(run_spec, spec, str((out / "runs" / run_name(spec)).resolve()))
                owner[future] = (cell, gap, spec)
                pool.add(future)

        def take(cell, gap, spec, result):
            results.append(result)
            table.add(spec, result)
            # a run that failed counts as not avoided (reported in the table and report)
            cells[cell].feed(gap, bool(result.get("ok")) and result.get("collision") is False)
            if cells[cell].result is not None:
                bar.update()
            else:
                advance(cell)

        try:
            for cell in cells:
                advance(cell)
            for future in pool:
                cell, gap, spec = owner.pop(future)
                try:
                    result = future.result()
                except Exception as exc:
                    result = {"scenario": spec["scenario"]["name"], "controller": cell[0], "ok": False,
                              "error": f"{type(exc).__name__}: {exc}", "spec_hash": spec_hash(spec), "attempts": 2}
                take(cell, gap, spec, result)
        except KeyboardInterrupt:
            engine.client.cancel(list(owner))
            raise
        finally:
            bar.close()
            table.flush()
    wall = time.monotonic() - t0
    grid = [{"controller": c, "speed_kph": v, "mu": m, "min_gap_m": b.result[0], "censored": b.result[1]}
            for (c, v, m), b in cells.items()]
    return grid, results, {"wall_s": round(wall, 1), "workers": n_workers, "gap_min_m": gap_min, "gap_max_m": gap_max,
                           "runs": len(results), "failed": sum(not r.get("ok") for r in results), "table": str(table.path)}


def _grid_of(cells: list, controller: str, speeds, mus) -> np.ndarray:
    """min gap [m] at [mu index, speed index]; NaN where it collides even at the largest gap."""
    g = np.full((len(mus), len(speeds)), np.nan)
    for c in cells:
        if c["controller"] == controller and c["min_gap_m"] is not None:
            g[mus.index(c["mu"]), speeds.index(c["speed_kph"])] = c["min_gap_m"]
    return g


def write_report(cells: list, results: list, meta: dict, speeds, mus, controllers, out: Path) -> Path:
    from tools.study import heatmap_png, worst_runs_md
    lines = ["# hil limits: the avoidance-limit map", "",
             f"Smallest trigger gap [m] at which each controller avoids the stationary lead, by bisection to "
             f"{GAP_TOL_M} m between {meta['gap_min_m']} m (the smallest the DBC's c2 signal carries) and "
             f"{meta['gap_max_m']} m; the reference scales with the gap as `from_c2` does. "
             f"'≤' marks a cell that avoids even at the smallest gap; '–' one that collides at the largest. "
             f"{meta['runs']} runs, {meta['failed']} failed, {meta['wall_s']} s on {meta['workers']} workers.", ""]
    grids = {c: _grid_of(cells, c, list(speeds), list(mus)) for c in controllers}
    unsolved = {}       # (controller, speed, mu) whose ECU fell back on most cycles of some run
    for r in results:
        sc = r.get("scenario_info") or {}
        cycles = r.get("ecu_cycles") or sc.get("duration_s", 0.0) / ECU_CYCLE_S
        if r.get("ok") and cycles and (r.get("fallback_cycles") or 0) > FALLBACK_SHARE * cycles:
            speed, mu = _cell_of(r["scenario"])
            unsolved[(r["controller"], speed, mu)] = True
    for c in controllers:
        censored = {(x["speed_kph"], x["mu"]) for x in cells if x["controller"] == c and x["censored"]}
        heatmap_png(grids[c], speeds, mus, "speed [km/h]", "μ", "smallest gap [m]", out / f"limits_{c}.png",
                    f"{c}: smallest avoiding trigger gap", cmap="viridis_r")
        lines += [f"## {c}", "", f"![{c}](limits_{c}.png)", "",
                  "| μ \\ km/h | " + " | ".join(f"{v:g}" for v in speeds) + " |", "|---" * (len(speeds) + 1) + "|"]
        for i, m in enumerate(mus):
            row = [("≤" if (v, m) in censored else "") + (f"{grids[c][i, j]:.2f}" if np.isfinite(grids[c][i, j]) else "–")
                   + ("†" if (c, v, m) in unsolved else "") for j, v in enumerate(speeds)]
            lines.append(f"| {m:g} | " + " | ".join(row) + " |")
        lines.append("")
    if unsolved:
        lines += [f"† the ECU's solver failed (fallback) on more than {FALLBACK_SHARE:.0%} of the cycles of a run in this "
                  "cell: the map there shows the fallback, not the controller.", ""]
    nmpc, base = "planar", [c for c in controllers if c != "planar"]
    if nmpc in grids and base:
        big = meta["gap_max_m"] + GAP_TOL_M        # "collides at every gap" as just beyond the largest
        fill = {c: np.where(np.isfinite(grids[c]), grids[c], big) for c in controllers}
        best_base = np.minimum.reduce([fill[c] for c in base])
        diff = best_base - fill[nmpc]              # > 0: a band of gaps where the NMPC avoids and every baseline hits
        heatmap_png(diff, speeds, mus, "speed [km/h]", "μ", "gap band [m]", out / "limits_difference.png",
                    f"best baseline's gap - {nmpc}'s gap (> 0: NMPC avoids, baselines hit)", cmap="RdBu", centred=True)
        wins = [(speeds[j], mus[i], diff[i, j]) for i in range(len(mus)) for j in range(len(speeds)) if diff[i, j] > 0]
        losses = [(speeds[j], mus[i], diff[i, j]) for i in range(len(mus)) for j in range(len(speeds)) if diff[i, j] < 0]
        lines += ["## The integrated NMPC against each baseline", ""]
        for b in base:
            d = fill[b] - fill[nmpc]
            lines.append(f"- {nmpc} against {b}: a smaller gap in {int((d > 0).sum())} cells, a larger one in "
                         f"{int((d < 0).sum())}, equal in {int((d == 0).sum())}.")
        lines.append("")
        lines += ["## Where the integrated NMPC avoids the lead that every baseline hits", "",
                  "![difference](limits_difference.png)", "",
                  f"{len(wins)} of {diff.size} cells have a band of gaps where {nmpc} avoids and "
                  f"{' and '.join(base)} both collide" + (": " + ", ".join(f"{v:g} km/h μ {m:g} ({d:.2f} m)" for v, m, d in wins)
                                                          if wins else "") + ".",
                  f"{len(losses)} cells where a baseline avoids at a smaller gap than {nmpc}"
                  + (": " + ", ".join(f"{v:g} km/h μ {m:g} ({-d:.2f} m)" for v, m, d in losses) if losses else "") + ".", ""]
    lines += worst_runs_md([r for r in results if not r.get("ok")], out) if any(not r.get("ok") for r in results) else []
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _floats(text: str, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--{what} {text!r}: give comma-separated numbers, e.g. 60,80,100") from None
    if not vals:
        raise ValueError(f"--{what} is empty; give comma-separated numbers")
    return vals


def main(args) -> int:
    from tools.campaign import check_engine_args, parse_controllers, prune_traces
    bad = check_engine_args(args, "hil limits")
    if bad:
        print(bad, file=sys.stderr)
        return 2
    controllers = parse_controllers(args.controllers, "hil limits")
    if controllers is None:
        return 2
    try:
        speeds, mus = _floats(args.speeds, "speeds"), _floats(args.mus, "mus")
    except ValueError as exc:
        print(f"hil limits: {exc}", file=sys.stderr)
        return 2
    if args.gap_max <= smallest_gap_m():
        print(f"hil limits: --gap-max {args.gap_max} must exceed the smallest gap the DBC carries, {smallest_gap_m()} m",
              file=sys.stderr)
        return 2
    out = Path(args.output)
    try:
        cells, results, meta = run_limits(out, controllers, speeds, mus, args.workers, args.scheduler, args.gap_max)
    except KeyboardInterrupt:
        print(f"hil limits: interrupted; run the same command again to resume from {out / 'results.parquet'}", file=sys.stderr)
        return 130
    if not args.keep_traces:
        prune_traces(results, set())
    report = write_report(cells, results, meta, speeds, mus, controllers, out)
    (out / "limits.json").write_text(json.dumps({**meta, "cells": cells}, indent=1))
    if args.json:
        print(json.dumps({"wall_s": meta["wall_s"], "workers": meta["workers"], "runs": meta["runs"],
                          "failed": meta["failed"], "report": str(report),
                          "cells": [{k: c[k] for k in ("controller", "speed_kph", "mu", "min_gap_m")} for c in cells]}))
    else:
        print(f"{len(cells)} cells, {meta['runs']} runs in {meta['wall_s']} s; report: {report}")
    return 0 if meta["failed"] == 0 else 1
