"""`hil campaign`: the paper's scenario sets x controllers, each run real processes on a
bus of its own (lockstep by default), several in parallel; resumable; report beside the paper."""

import json
import sys
import time
import traceback
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from tqdm import tqdm

SETS = {"1": 1, "2": 2, "3": 3, "4": 4, "prebrake": 5, "6": 6, "paper-fit": 7}


def scenarios_for(set_arg: str) -> list[str]:
    from plant.scenario import list_scenarios, load_scenario
    if set_arg == "all":
        wanted = set(SETS.values())
    elif set_arg in SETS:
        wanted = {SETS[set_arg]}
    else:
        raise ValueError(f"unknown set {set_arg!r}; use 1, 2, 3, 4, prebrake, 6, paper-fit or all")
    return [name for name in list_scenarios() if load_scenario(name).set_id in wanted]


def run_one(scenario: str, controller: str, run_dir: Path, lockstep: bool) -> dict:
    from tools.analyze import analyze
    from tools.session import free_port, run_session
    t0 = time.monotonic()
    try:
        run = run_session(f"loopback:{free_port()}", scenario, controller, run_dir, lockstep=lockstep,
                          plant_timeout_s=300.0)
        if run["plant"] is None or run["plant"].get("error") or run["ecu"] is None:
            raise RuntimeError((run["plant"] or {}).get("error") or f"run incomplete; logs in {run_dir}")
        kpis = analyze(run["trace"], truth_path=run["truth"])   # per-run plots: `hil analyze RUN/trace.log --plots`
        ecu = run["ecu"]
        scen = kpis.get("scenario") or {}
        result = {**{k: v for k, v in kpis.items() if not isinstance(v, (dict, list))},
                  "scenario": Path(scenario).stem, "controller": controller, "set": scen.get("set_id"), "scenario_info": scen,
                  "deadline_misses": ecu["deadline_misses"], "solver_failures": ecu["solver_failures"],
                  "fallback_cycles": ecu["fallback_cycles"], "solve_ms_p50": ecu["solve_ms_p50"],
                  "solve_ms_p99": ecu["solve_ms_p99"], "solve_ms_max": ecu["solve_ms_max"],
                  "gate_rejected": run["plant"]["gate"]["rejected_total"], "ok": True}
    except Exception as exc:   # a failed run is a row in the table, not the end of the campaign
        result = {"scenario": Path(scenario).stem, "controller": controller, "ok": False,
                  "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
                  "traceback": traceback.format_exc(limit=3)}
    result["wall_s"] = round(time.monotonic() - t0, 2)
    (run_dir / "result.json").write_text(json.dumps(result, indent=1, default=str))
    return result


def campaign(set_arg="all", controllers=("planar", "nl-bicycle", "lin-bicycle"), mode="lockstep", jobs=2, out_dir="out/campaign",
             scenarios=None):
    """Run every scenario of `set_arg` (or the explicit `scenarios`: names or .toml paths) with
    every controller; returns a summary and writes report.md / results.json into out_dir."""
    from ecu import codegen
    from tools.report import write_report
    out = Path(out_dir)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    for controller in controllers:
        codegen.build(controller, progress=True)
    todo, results = [], []
    for scenario in (scenarios or scenarios_for(set_arg)):
        for controller in controllers:
            run_dir = out / "runs" / f"{Path(scenario).stem}__{controller}"
            done = run_dir / "result.json"
            if done.exists():
                previous = json.loads(done.read_text())
                if previous.get("ok"):
                    results.append(previous)      # resumable: finished runs are kept
                    continue
            todo.append((scenario, controller, run_dir))
    t0 = time.monotonic()
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool, \
            tqdm(total=len(todo), desc="campaign", unit="run", file=sys.stderr) as bar:
        futures = {pool.submit(run_one, s, c, d, mode == "lockstep"): (s, c) for s, c, d in todo}
        for future in as_completed(futures):
            result = future.result()
            results.append(result)
            bar.set_postfix_str(f"{result['scenario']}/{result['controller']} {'ok' if result['ok'] else 'FAILED'}")
            bar.update()
    wall = time.monotonic() - t0
    report = write_report(results, out)
    return {"runs": len(results), "failed": sum(not r["ok"] for r in results), "ran_now": len(todo),
            "wall_s": round(wall, 1), "report": str(report), "results": str(out / "results.json")}


def main(args) -> int:
    controllers = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    from ecu.controller import CONTROLLERS
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown:
        print(f"hil campaign: unknown controller(s) {', '.join(unknown)}; choose from {', '.join(CONTROLLERS)}", file=sys.stderr)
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
        summary = campaign(args.set, controllers, args.mode, args.jobs, args.output, scenarios)
    except ValueError as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0 if summary["failed"] == 0 else 1
