"""`hil montecarlo SPEC.toml --samples N --seed S -o DIR`: uncertain plant and scenario drawn
from stated distributions, the same N samples for every controller (paired), on the Dask
engine; per controller the collision probability with its 95 % (Wilson) interval and the
DTC distribution. Sample i is drawn from its own generator seeded (S, i): reproducible, and
the first N samples of a larger study are the same runs.

SPEC.toml (example: tools/specs/montecarlo.toml): base, controllers and [uncertain], whose
keys are
- a plant parameter of plant/params/sedan.toml (mass_kg, yaw_inertia_kgm2, ...) or a
  scenario key (mu, wind_kph, speed_kph, ...), with mode "scale" (x factor) or "add";
- cg_shift_m: the CG moves forward by this much (lf - d, lr + d; the wheelbase is kept);
- tyre_stiffness_scale: both axles' cornering stiffness (lambda_ky) x factor;
- friction_scale: the road's peak friction / the μ the ECU is told. The scenario's mu is what
  the plant announces on the bus and the ECU uses; the road's friction is scaled through the
  parameter file (mu_ref_x, mu_ref_y divided by the factor). Worn tyres and a wrong friction
  estimate are both this one factor in this plant.
and whose values are {dist = "normal", mean, sd} or {dist = "uniform", low, high}.
The scenario carries a constant cross-wind only; gusts (wind varying in time) are not a
scenario key, so wind_kph is drawn per run instead.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from tools.study import SpecError, controllers_of, load_spec, wilson_interval

KNOWN = {"base", "controllers", "uncertain"}
DERIVED = {"cg_shift_m", "tyre_stiffness_scale", "friction_scale"}


def _draw(rng, dist: dict, key: str, name: str) -> float:
    kind = dist.get("dist")
    if kind == "normal" and {"mean", "sd"} <= set(dist):
        return float(rng.normal(dist["mean"], dist["sd"]))
    if kind == "uniform" and {"low", "high"} <= set(dist):
        return float(rng.uniform(dist["low"], dist["high"]))
    raise SpecError(f"{name}: [uncertain] {key} = {dist!r}; write {{dist = \"normal\", mean = M, sd = S}} "
                    "or {dist = \"uniform\", low = A, high = B}")


def draw_sample(uncertain: dict, seed: int, index: int, base_scenario: dict, base_params: dict, name: str):
    """(scenario overrides, plant-parameter overrides, drawn values) of sample `index`."""
    rng = np.random.default_rng([seed, index])
    sc, pp, drawn = {}, {}, {}
    for key in sorted(uncertain):
        dist = uncertain[key]
        if not isinstance(dist, dict):
            raise SpecError(f"{name}: [uncertain] {key} must be a table like {{dist = \"normal\", mean = 1.0, sd = 0.05}}")
        value = _draw(rng, dist, key, name)
        drawn[key] = value
        if key == "cg_shift_m":
            pp["lf_m"], pp["lr_m"] = base_params["lf_m"] - value, base_params["lr_m"] + value
        elif key == "tyre_stiffness_scale":
            pp["lambda_ky_front"] = base_params["lambda_ky_front"] * value
            pp["lambda_ky_rear"] = base_params["lambda_ky_rear"] * value
        elif key == "friction_scale":
            pp["mu_ref_x"], pp["mu_ref_y"] = base_params["mu_ref_x"] / value, base_params["mu_ref_y"] / value
        else:
            mode = dist.get("mode", "scale")
            if mode not in ("scale", "add"):
                raise SpecError(f"{name}: [uncertain] {key}: mode = {mode!r}; use \"scale\" or \"add\"")
            target, base = (pp, base_params) if key in base_params else (sc, base_scenario)
            if key not in base or key == "name":
                raise SpecError(f"{name}: [uncertain] {key!r} is neither a plant parameter, a scenario key nor one of "
                                f"{', '.join(sorted(DERIVED))}")
            target[key] = base[key] * value if mode == "scale" else base[key] + value
    return sc, pp, drawn


def build_specs(spec: dict, samples: int, seed: int, name: str) -> list:
    from plant.scenario import ScenarioError
    from tools.runspec import base_params, make_spec, scenario_keys
    try:
        keys = scenario_keys(spec.get("base", "nominal"))
    except ScenarioError as exc:
        raise SpecError(f"{name}: base: {exc}") from None
    params = base_params()
    specs = []
    for i in range(samples):
        sc, pp, drawn = draw_sample(spec.get("uncertain") or {}, seed, i, keys, params, name)
        for ctrl in controllers_of(spec, name):
            s = make_spec(keys, ctrl, scenario_overrides=sc, params_overrides=pp, seed=seed,
                          name=f"mc{seed}_{i:04d}")
            s["sample"] = {"index": i, **drawn}
            specs.append(s)
    return specs


def summarise(results: list) -> dict:
    """Per controller: collision probability, its 95 % interval, DTC percentiles, run counts."""
    out = {}
    for ctrl in sorted({r["controller"] for r in results}):
        ok = [r for r in results if r["controller"] == ctrl and r.get("ok")]
        k = sum(bool(r.get("collision")) for r in ok)
        lo, hi = wilson_interval(k, len(ok))
        dtc = np.array([r["dtc_m"] for r in ok if r.get("dtc_m") is not None], dtype=float)
        pct = (lambda q, dtc=dtc: round(float(np.percentile(dtc, q)), 4) if dtc.size else None)
        out[ctrl] = {"runs": len(ok), "failed": sum(1 for r in results if r["controller"] == ctrl and not r.get("ok")),
                     "collisions": k, "collision_prob": round(k / len(ok), 4) if ok else None,
                     "ci95_low": round(lo, 4), "ci95_high": round(hi, 4),
                     "dtc_m_p05": pct(5), "dtc_m_p50": pct(50), "dtc_m_p95": pct(95)}
    return out


def write_report(results: list, summary: dict, meta: dict, out: Path) -> Path:
    from tools.study import histogram_png, worst_runs_md
    lines = ["# hil montecarlo", "", f"{meta['samples']} samples per controller, seed {meta['seed']}, base "
             f"{meta['base']}; uncertain: " + ", ".join(f"{k} {v}" for k, v in meta["uncertain"].items()), "",
             "| controller | runs | failed | collisions | P(collision) | 95 % interval | DTC p05 [m] | DTC p50 [m] | DTC p95 [m] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c, s in summary.items():
        lines.append(f"| {c} | {s['runs']} | {s['failed']} | {s['collisions']} | {s['collision_prob']} | "
                     f"[{s['ci95_low']:.3f}, {s['ci95_high']:.3f}] | {s['dtc_m_p05']} | {s['dtc_m_p50']} | {s['dtc_m_p95']} |")
    lines += ["", "Interval: Wilson score, 95 %. The same samples run with every controller.", ""]
    histogram_png({c: [r["dtc_m"] for r in results if r["controller"] == c and r.get("ok") and r.get("dtc_m") is not None]
                   for c in summary}, "DTC [m]", out / "dtc_hist.png", "DTC distribution (Monte Carlo)")
    lines += ["![DTC distribution](dtc_hist.png)", ""] + worst_runs_md(results, out)
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def main(args) -> int:
    from tools.campaign import check_engine_args, prune_traces, run_specs
    from tools.runspec import spec_hash
    from tools.study import worst_runs
    bad = check_engine_args(args, "hil montecarlo") or (
        f"hil montecarlo: --samples must be at least 1, got {args.samples}" if args.samples < 1 else None)
    if bad:
        print(bad, file=sys.stderr)
        return 2
    try:
        spec = load_spec(args.spec, KNOWN)
        specs = build_specs(spec, args.samples, args.seed, Path(args.spec).name)
    except (SpecError, ValueError) as exc:
        print(f"hil montecarlo: {exc}", file=sys.stderr)
        return 2
    out = Path(args.output)
    try:
        done = run_specs(specs, out, workers=args.workers, scheduler=args.scheduler, desc="montecarlo")
    except KeyboardInterrupt:
        print(f"hil montecarlo: interrupted; run the same command again to resume from {out / 'results.parquet'}",
              file=sys.stderr)
        return 130
    results = done["results"]
    samples = {spec_hash(s): s["sample"] for s in specs}
    for r in results:
        r["sample"] = samples.get(r.get("spec_hash"))
    if not args.keep_traces:
        prune_traces(results, {r.get("spec_hash") for r in worst_runs(results)})
    summary = summarise(results)
    meta = {"samples": args.samples, "seed": args.seed, "base": spec.get("base", "nominal"),
            "uncertain": spec.get("uncertain") or {}}
    report = write_report(results, summary, meta, out)
    (out / "results.json").write_text(json.dumps({"summary": summary, **meta, "runs": results}, indent=1, default=str))
    if args.json:
        print(json.dumps({"wall_s": done["wall_s"], "workers": done["workers"], "controllers": summary,
                          "report": str(report), "table": done["table"]}))
    else:
        for c, s in summary.items():
            print(f"{c:<12} P(collision) {s['collision_prob']} [{s['ci95_low']:.3f}, {s['ci95_high']:.3f}]  "
                  f"DTC p05 {s['dtc_m_p05']} m  ({s['runs']} runs, {s['failed']} failed)")
        print(f"report: {report}")
    return 0 if all(s["failed"] == 0 for s in summary.values()) else 1
