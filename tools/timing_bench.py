"""`hil timing-bench`: the ECU process's timing figures over repeated real-time runs.

One demo run is ~210 cycles, so its p99 is the 2nd-3rd worst cycle and moves a lot from run
to run on a shared 2-core machine; this runs the demo (fresh plant, ECU, recorder and bus
processes each time) `--runs` times and reports every run and the median and worst over the
runs, beside the ECU's timing targets (docs/timing.md §7). It is the benchmark behind the timing changes in the
git log; a PNG shows the runs against the targets.

    hil timing-bench [--runs 5] [--scenario nominal] [--controller planar] [-o out/timing] [--json]
                     [--ecu-arg=--send-slot-ms=2.0 ...]   # A/B of an ECU option
"""

import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dbc.limits import ECU_CYCLE_S

# the ECU's timing targets (docs/timing.md §7) (this machine, loopback bus, nominal scenario, real time)
TARGETS = {"deadline_misses": 0, "period_ms_mean_dev": 0.35, "period_ms_p99_dev": 1.0, "latency_ms_p99": 3.0}
FIGURES = ("deadline_misses", "period_ms_mean", "period_ms_p99_dev", "ecu_period_ms_p99_dev", "latency_ms_p50",
           "latency_ms_p99", "input_age_ms_p99", "solve_ms_p50", "solve_ms_p99", "feedback_ms_p50", "feedback_ms_p99",
           "lateness_ms_p99", "dtc_m")


def one_run(out_dir: Path, scenario: str, controller: str, bus: str, ecu_args=()) -> dict:
    from tools.demo import demo
    report = demo(bus, scenario, controller, str(out_dir), ecu_args=ecu_args)
    ecu = json.loads((out_dir / "ecu.json").read_text())
    return {"deadline_misses": report["deadline_misses"], "period_ms_mean": report["period_ms_mean"],
            "period_ms_p99_dev": report["period_ms_p99_dev"],          # on the bus (the trace)
            "ecu_period_ms_p99_dev": ecu["period_ms_p99_dev"],          # at the ECU's hand-over to the bus
            "latency_ms_p50": ecu["latency_ms_p50"], "latency_ms_p99": ecu["latency_ms_p99"],
            "input_age_ms_p99": ecu["input_age_ms_p99"], "solve_ms_p50": ecu["solve_ms_p50"],
            "solve_ms_p99": ecu["solve_ms_p99"], "feedback_ms_p50": ecu["feedback_ms_p50"],
            "feedback_ms_p99": ecu["feedback_ms_p99"], "lateness_ms_p99": ecu["lateness_ms_p99"],
            "speculation_hits": ecu.get("speculation_hits"), "cycles": ecu["cycles"],
            "latency_parts_ms_p99": ecu["latency_parts_ms_p99"], "dtc_m": report["dtc_m"],
            "collision": report["collision"]}


def met(run: dict) -> dict:
    return {"deadline_misses": run["deadline_misses"] <= TARGETS["deadline_misses"],
            "period_ms_mean": abs(run["period_ms_mean"] - ECU_CYCLE_S * 1e3) <= TARGETS["period_ms_mean_dev"],
            "period_ms_p99_dev": run["period_ms_p99_dev"] <= TARGETS["period_ms_p99_dev"],
            "latency_ms_p99": run["latency_ms_p99"] <= TARGETS["latency_ms_p99"],
            "collision": not run["collision"]}


def bench(runs: int, scenario: str, controller: str, out: Path, bus: str = "loopback", ecu_args=()) -> dict:
    results = []
    with tqdm(total=runs, desc="timing-bench", unit="run", file=sys.stderr) as bar:
        for i in range(runs):
            results.append(one_run(out / f"run{i}", scenario, controller, bus, ecu_args))
            bar.set_postfix(lat_p99=results[-1]["latency_ms_p99"], dev_p99=round(results[-1]["period_ms_p99_dev"], 3))
            bar.update()
    summary = {name: {"median": float(np.median([r[name] for r in results])),
                      "worst": float(max(r[name] for r in results)) if name != "dtc_m" else float(min(r[name] for r in results))}
               for name in FIGURES}
    passed = {k: sum(met(r)[k] for r in results) for k in met(results[0])}
    report = {"scenario": scenario, "controller": controller, "ecu_args": list(ecu_args), "runs": runs, "targets": TARGETS,
              "runs_meeting_target": passed, "summary": summary, "per_run": results}
    (out / "timing_bench.json").write_text(json.dumps(report, indent=1))
    from tools.plots import timing_runs
    report["plot"] = str(timing_runs(results, {"latency_ms_p99": TARGETS["latency_ms_p99"],
                                               "period_ms_p99_dev": TARGETS["period_ms_p99_dev"]},
                                     out / "timing_bench.png"))
    return report


def main(args) -> int:
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    from tools.session import secure_profile
    try:
        with secure_profile(getattr(args, "secure", False)):
            report = bench(args.runs, args.scenario, args.controller, out, args.bus, args.ecu_arg or ())
        report["secure"] = bool(getattr(args, "secure", False))
    except (RuntimeError, ValueError) as exc:
        print(f"hil timing-bench: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({k: v for k, v in report.items() if k != "per_run"}, indent=1))
        return 0
    print(f"{report['runs']} runs of {report['scenario']} with {report['controller']} (median / worst):")
    for name, v in report["summary"].items():
        print(f"  {name:24s} {v['median']:9.3f} / {v['worst']:9.3f}")
    print("  runs meeting each target: " + ", ".join(f"{k} {n}/{report['runs']}" for k, n in report["runs_meeting_target"].items()))
    print(f"  plot {report['plot']}, per-run figures {out / 'timing_bench.json'}")
    return 0
