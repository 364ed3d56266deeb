"""`hil sweep SPEC.toml -o DIR`: a full grid over scenario keys (speed_kph, mu, c2, wind_kph,
trigger_gap_m, ...) x controllers x calibrations, on the Dask engine; report.md with plots.

SPEC.toml (example: tools/specs/sweep.toml):
    base = "nominal"                       # scenario name or .toml path the grid starts from
    controllers = ["planar", "lin-bicycle"]
    calibrations = ["default"]
    [fixed]                                # keys set on every run
    ref_slope = "from_c2"
    [grid]                                 # key -> list of values; the runs are the product
    speed_kph = [80.0, 100.0]
    mu = [0.5, 0.9]
"""

from __future__ import annotations

import itertools
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from tools.study import SpecError, controllers_of, load_spec

KNOWN = {"base", "controllers", "calibrations", "fixed", "grid"}


def _tag(key: str, value) -> str:
    short = {"speed_kph": "v", "mu": "mu", "c2": "c2_", "wind_kph": "w", "trigger_gap_m": "gap"}.get(key, key)
    return f"{short}{value:g}" if isinstance(value, (int, float)) else f"{short}{value}"


def build_specs(spec: dict, name: str) -> tuple[list, dict]:
    from plant.scenario import _NUMERIC_KEYS, ScenarioError, load_scenario
    from tools.runspec import dump_toml, make_spec, scenario_keys
    base = spec.get("base", "nominal")
    try:
        keys = scenario_keys(base)
    except ScenarioError as exc:
        raise SpecError(f"{name}: base: {exc}") from None
    grid = spec.get("grid") or {}
    if not isinstance(grid, dict) or not grid or any(not isinstance(v, list) or not v for v in grid.values()):
        raise SpecError(f"{name}: [grid] needs at least one key = [values, ...]")
    for key in list(grid) + list(spec.get("fixed") or {}):
        if key not in keys or key == "name":
            raise SpecError(f"{name}: {key!r} is not a scenario key; use one of {', '.join(sorted(_NUMERIC_KEYS))}")
    calibrations = spec.get("calibrations", ["default"])
    specs = []
    for combo in itertools.product(*grid.values()):
        point = dict(zip(grid, combo))
        run = {**keys, **(spec.get("fixed") or {}), **point}
        run["name"] = "_".join([keys["name"], *(_tag(k, v) for k, v in point.items())])
        with tempfile.TemporaryDirectory() as tmp:      # one invalid point stops the sweep up front
            check = Path(tmp) / "point.toml"
            check.write_text(dump_toml({k: v for k, v in run.items() if k != "name"}))
            try:
                load_scenario(check)
            except ScenarioError as exc:
                raise SpecError(f"{name}: grid point {point}: {str(exc).split(': ', 1)[-1]}") from None
        for cal in calibrations:
            for ctrl in controllers_of(spec, name):
                specs.append(make_spec(run, ctrl, calibration=cal))
    return specs, grid


def write_report(results: list, grid: dict, out: Path) -> Path:
    from tools.study import histogram_png, worst_runs_md
    ok = [r for r in results if r.get("ok")]
    ctrls = sorted({r["controller"] for r in results})
    lines = ["# hil sweep", "", f"{len(results)} runs ({len(ok)} ok, {len(results) - len(ok)} failed); grid "
             + ", ".join(f"{k} = {v}" for k, v in grid.items()), "",
             "| controller | runs | collisions | DTC min [m] | DTC median [m] |", "|---|---|---|---|---|"]
    for c in ctrls:
        d = [r["dtc_m"] for r in ok if r["controller"] == c and r.get("dtc_m") is not None]
        col = sum(bool(r.get("collision")) for r in ok if r["controller"] == c)
        lines.append(f"| {c} | {len(d)} | {col} | {min(d) if d else float('nan'):.3f} | "
                     f"{float(np.median(d)) if d else float('nan'):.3f} |")
    lines.append("")
    histogram_png({c: [r["dtc_m"] for r in ok if r["controller"] == c and r.get("dtc_m") is not None] for c in ctrls},
                  "DTC [m]", out / "dtc_hist.png", "DTC over the sweep")
    lines += ["![DTC distribution](dtc_hist.png)", ""]
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    for key, values in grid.items():     # DTC against each axis, averaged over the others
        if len(values) < 2 or not all(isinstance(v, (int, float)) for v in values):
            continue
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for c in ctrls:
            ys = [np.mean([r["dtc_m"] for r in ok if r["controller"] == c and r.get("dtc_m") is not None
                           and r.get("sweep", {}).get(key) == v] or [np.nan]) for v in values]
            ax.plot(values, ys, "o-", label=c)
        ax.set_xlabel(key)
        ax.set_ylabel("mean DTC [m]")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / f"dtc_vs_{key}.png", dpi=110)
        plt.close(fig)
        lines += [f"![DTC vs {key}](dtc_vs_{key}.png)", ""]
    lines += worst_runs_md(results, out)
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def main(args) -> int:
    from tools.campaign import check_engine_args, prune_traces, run_specs
    from tools.study import worst_runs
    bad = check_engine_args(args, "hil sweep")
    if bad:
        print(bad, file=sys.stderr)
        return 2
    try:
        spec = load_spec(args.spec, KNOWN)
        specs, grid = build_specs(spec, Path(args.spec).name)
    except (SpecError, ValueError) as exc:
        print(f"hil sweep: {exc}", file=sys.stderr)
        return 2
    out = Path(args.output)
    try:
        done = run_specs(specs, out, workers=args.workers, scheduler=args.scheduler, desc="sweep")
    except KeyboardInterrupt:
        print(f"hil sweep: interrupted; run the same command again to resume from {out / 'results.parquet'}", file=sys.stderr)
        return 130
    from tools.runspec import spec_hash
    results = done["results"]
    by_hash = {spec_hash(s): s for s in specs}
    for r in results:
        s = by_hash.get(r.get("spec_hash"))
        r["sweep"] = {k: s["scenario"][k] for k in grid} if s else {}
    if not args.keep_traces:
        prune_traces(results, {r.get("spec_hash") for r in worst_runs(results)})
    report = write_report(results, grid, out)
    (out / "results.json").write_text(json.dumps({"runs": results}, indent=1, default=str))
    summary = {"runs": len(results), "failed": sum(not r["ok"] for r in results), "wall_s": done["wall_s"],
               "workers": done["workers"], "report": str(report), "table": done["table"]}
    print(json.dumps(summary))
    return 0 if summary["failed"] == 0 else 1
