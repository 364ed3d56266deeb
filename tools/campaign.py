"""`hil campaign`: the paper's scenario sets x controllers on the Dask engine (tools.engine),
each run real processes on a bus of its own (lockstep by default); rows go to the Parquet
table as runs finish (tools.table), so a stopped campaign resumes; report beside the paper.

`run_specs` is the shared core of campaign, sweep and montecarlo: specs in, rows out."""

import json
import sys
import time
from pathlib import Path

SETS = {"1": 1, "2": 2, "3": 3, "4": 4, "prebrake": 5, "6": 6, "paper-fit": 7}
PAPER_SETS = {1, 2, 3, 4, 5}      # `--set all`: the paper's sets (72 runs); 6 and paper-fit by name, or `everything`
CONTROLLERS_DEFAULT = "planar,nl-bicycle,lin-bicycle"
TRACE_FILES = ("trace.log", "truth.csv")


def scenarios_for(set_arg: str) -> list[str]:
    from plant.scenario import list_scenarios, load_scenario
    if set_arg == "all":
        wanted = PAPER_SETS
    elif set_arg == "everything":
        wanted = set(SETS.values())
    elif set_arg in SETS:
        wanted = {SETS[set_arg]}
    else:
        raise ValueError(f"unknown set {set_arg!r}; use 1, 2, 3, 4, prebrake, 6, paper-fit, all (the paper's) or everything")
    return [name for name in list_scenarios() if load_scenario(name).set_id in wanted]


def run_specs(specs: list, out_dir, workers=None, scheduler=None, desc="campaign") -> dict:
    """Run every spec not already ok in out_dir's table; returns {"results", "ran_now", "wall_s",
    "workers", "table"}. Ctrl-C: the table keeps what finished; KeyboardInterrupt propagates."""
    from tools.engine import Engine
    from tools.runspec import run_name, run_spec, spec_hash
    from tools.table import TABLE_NAME, ResultsTable
    out = Path(out_dir)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    table = ResultsTable(out / TABLE_NAME)
    by_key, results, todo = {}, [], []
    for spec in specs:
        key = spec_hash(spec)
        by_key[key] = spec
        previous = table.done(key)
        if previous is not None:
            results.append(previous)            # resumable: finished runs are kept
            continue
        run_dir = (out / "runs" / run_name(spec)).resolve()
        (run_dir / ".attempts").unlink(missing_ok=True)
        todo.append((key, (spec, str(run_dir))))
    controllers = sorted({s["controller"] for s in specs})
    t0 = time.monotonic()

    def finished(key, value):
        if isinstance(value, BaseException):     # the task never returned: its worker died twice
            spec = by_key[key]
            value = {"scenario": spec["scenario"]["name"], "controller": spec["controller"], "ok": False,
                     "error": f"{type(value).__name__}: {str(value).splitlines()[0] if str(value) else ''}",
                     "spec_hash": key, "attempts": 2}
        if value.get("attempts", 1) > 1:
            print(f"{run_name(by_key[key])}: its worker died; retried ({'ok' if value['ok'] else value['error']})",
                  file=sys.stderr)
        results.append(value)
        table.add(by_key[key], value)

    with Engine(workers=workers, scheduler=scheduler, controllers=controllers) as engine:
        n_workers = engine.n_workers
        try:
            if todo:
                engine.run(run_spec, todo, finished, desc=desc)
        finally:
            table.flush()
    return {"results": results, "ran_now": len(todo), "wall_s": round(time.monotonic() - t0, 1),
            "workers": n_workers, "table": str(table.path)}


def prune_traces(results: list, keep: set) -> None:
    """Delete the trace and truth of ok runs whose spec hash is not in `keep` (disk for thousands of runs)."""
    for r in results:
        if r.get("ok") and r.get("spec_hash") not in keep and r.get("run_dir"):
            for name in TRACE_FILES:
                (Path(r["run_dir"]) / name).unlink(missing_ok=True)


def campaign(set_arg="all", controllers=("planar", "nl-bicycle", "lin-bicycle"), mode="lockstep", workers=None,
             out_dir="out/campaign", scenarios=None, scheduler=None, faults=None):
    """Run every scenario of `set_arg` (or the explicit `scenarios`: names or .toml paths) with
    every controller; returns a summary and writes report.md / results.json / results.parquet."""
    from tools.report import write_report
    from tools.runspec import make_spec
    out = Path(out_dir)
    specs = [make_spec(s, c, lockstep=mode == "lockstep", faults=faults)
             for s in (scenarios or scenarios_for(set_arg)) for c in controllers]
    done = run_specs(specs, out, workers=workers, scheduler=scheduler)
    results = done["results"]
    report = write_report(results, out)
    wall = done["wall_s"]
    return {"runs": len(results), "failed": sum(not r["ok"] for r in results), "ran_now": done["ran_now"],
            "wall_s": wall, "runs_per_s": round(done["ran_now"] / wall, 3) if wall > 0 else None,
            "workers": done["workers"], "report": str(report), "results": str(out / "results.json"),
            "table": done["table"]}


def check_engine_args(args, prog: str) -> str | None:
    if args.workers is not None and args.workers < 1:
        return f"{prog}: --workers must be at least 1, got {args.workers}"
    if args.scheduler and args.workers is not None:
        return f"{prog}: --workers sizes the LocalCluster; leave it out with --scheduler"
    if args.scheduler and "://" not in args.scheduler:
        return f"{prog}: --scheduler {args.scheduler!r} is not an address; write tcp://HOST:PORT"
    return None


def parse_controllers(text: str, prog: str):
    from ecu.controller import CONTROLLERS
    controllers = tuple(c.strip() for c in text.split(",") if c.strip())
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown or not controllers:
        print(f"{prog}: unknown controller(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(CONTROLLERS)}",
              file=sys.stderr)
        return None
    return controllers


def main(args) -> int:
    controllers = parse_controllers(args.controllers, "hil campaign")
    if controllers is None:
        return 2
    bad = check_engine_args(args, "hil campaign")
    if bad:
        print(bad, file=sys.stderr)
        return 2
    try:
        scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()] if args.scenarios else None
        if scenarios:
            from plant.scenario import ScenarioError, load_scenario
            try:
                for name in scenarios:
                    load_scenario(name)
            except ScenarioError as exc:
                print(f"hil campaign: {exc}", file=sys.stderr)
                return 2
        faults = getattr(args, "faults", None)
        if faults:
            from tools.faults import parse_spec
            parse_spec(faults)                 # a bad spec is a usage error before anything starts
        from tools.session import secure_profile
        with secure_profile(getattr(args, "secure", False)):      # LocalCluster workers inherit HIL_SECOC_KEY_FILE
            summary = campaign(args.set, controllers, args.mode, args.workers, args.output, scenarios, args.scheduler, faults)
    except ValueError as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hil campaign: interrupted; finished runs are in {Path(args.output) / 'results.parquet'}; "
              "run the same command again to resume", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"hil campaign: cannot reach the Dask scheduler ({exc}); start it or check --scheduler", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({k: summary[k] for k in ("runs", "failed", "wall_s", "runs_per_s", "workers", "results", "table")}))
    else:
        print(json.dumps(summary))
    return 0 if summary["failed"] == 0 else 1

