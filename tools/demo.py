"""`hil demo`: the main job. Build what is missing, bring up the bus, run plant, ECU and
recorder as separate processes in real time, stop them cleanly, keep the trace, analyse it."""

import json
import sys
from pathlib import Path

from dbc.bus import BusSpecError


def pick_bus() -> str:
    """vcan0 if usable; else bring it up where this kernel and user can; else the loopback bus."""
    from dbc.busenv import resolve
    from tools.vcan import vcan_up
    return resolve("auto", bring_up=vcan_up, prefix="hil demo: ")


def demo(bus="auto", scenario="nominal", controller="planar", out_dir="out/demo", lockstep=False, ecu_args=(),
         faults: str | None = None) -> dict:
    """The demo run; `faults`: a tools.faults spec, the ECU then sits behind the fault gateway."""
    from ecu import codegen
    from tools.analyze import analyze
    from tools.session import run_session
    if faults is not None:
        from tools.faults import parse_spec
        parse_spec(faults)                         # a bad spec fails here, before anything starts
    out = Path(out_dir)
    if bus == "auto":
        bus = pick_bus()
    print(f"hil demo: building the {controller} solver if missing ...", file=sys.stderr, flush=True)
    codegen.build(controller, progress=True)
    print(f"hil demo: running {scenario} with {controller} (plant, ECU, recorder as processes) ...", file=sys.stderr, flush=True)
    if faults is not None:
        print(f"hil demo: through the fault gateway: {faults}", file=sys.stderr, flush=True)
    run = run_session(bus, scenario, controller, out, lockstep=lockstep, ecu_args=tuple(ecu_args), faults=faults)
    if run["plant"] is None or run["ecu"] is None:
        raise RuntimeError(f"the run did not complete; see the logs in {out}/ (plant.txt, ecu.txt)")
    analysis = analyze(run["trace"], truth_path=run["truth"], plots_dir=str(out / "plots"))
    ecu = run["ecu"]
    report = {
        "bus": run["bus"], "scenario": scenario, "controller": controller,
        "cycles": ecu["cycles"], "deadline_misses": ecu["deadline_misses"], "fallback_cycles": ecu["fallback_cycles"],
        "overruns": ecu["overruns"], "solver_failures": ecu["solver_failures"],
        "period_ms_mean": analysis.get("period_ms_mean"), "period_ms_p99_dev": analysis.get("period_ms_p99_dev"),
        "period_ms_max_gap": analysis.get("period_ms_max_gap"),
        "latency_ms_p99": ecu["latency_ms_p99"], "input_age_ms_p99": ecu["input_age_ms_p99"],
        "lateness_ms_p99": ecu["lateness_ms_p99"],
        "solve_ms_p50": ecu["solve_ms_p50"], "solve_ms_p99": ecu["solve_ms_p99"], "solve_ms_max": ecu["solve_ms_max"],
        "feedback_ms_p50": ecu["feedback_ms_p50"], "feedback_ms_p99": ecu["feedback_ms_p99"],
        "dtc_m": analysis.get("dtc_m"), "collision": analysis.get("collision"),
        "overshoot_pct": analysis.get("overshoot_pct"), "y_rms_m": analysis.get("y_rms_m"),
        "settling_s": analysis.get("settling_s"), "rise_s": analysis.get("rise_s"),
        "bad_frames": analysis.get("bad_frames"), "tail_fault_cycles": analysis.get("tail_fault_cycles"),
        "ecu_stopped_at_scenario_end": bool(ecu.get("scenario_ended")), "plant_overruns": run["plant"]["overruns"],
        "gate_rejected": run["plant"]["gate"]["rejected_total"], "gate_timeouts": run["plant"]["gate"]["timeouts"],
        "fault_cycles": ecu["fault_cycles"], "faults": faults,
        "faults_done": (run["gateway"] or {}).get("faults_total") if faults is not None else None, "rt": ecu["rt"],
        "trace": run["trace"], "truth": run["truth"], "plots": str(out / "plots"),
        "secure": analysis.get("auth") is not None, "auth": analysis.get("auth"),
    }
    return report


def main(args) -> int:
    from tools.session import secure_profile
    try:
        with secure_profile(getattr(args, "secure", False)):
            report = demo(args.bus, args.scenario, args.controller, args.output, faults=getattr(args, "faults", None))
    except (BusSpecError, RuntimeError, ValueError) as exc:
        print(f"hil demo: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    collision = "COLLISION" if report["collision"] else "no collision"
    print(f"""
{report['scenario']} with {report['controller']} on {report['bus']}: {collision}, DTC {report['dtc_m']:.3f} m, \
overshoot {report['overshoot_pct']:.2f} %
  cycles {report['cycles']}, deadline misses {report['deadline_misses']}, fallback cycles {report['fallback_cycles']}, \
overruns {report['overruns']}, FAULT cycles after the plant's end {report['tail_fault_cycles']} \
(the ECU {'stopped at' if report['ecu_stopped_at_scenario_end'] else 'did not see'} the end of the scenario)
  command period {report['period_ms_mean']:.3f} ms mean, p99 deviation {report['period_ms_p99_dev']:.3f} ms, \
max gap {report['period_ms_max_gap']:.2f} ms
  latency tick->command p99 {report['latency_ms_p99']:.3f} ms, input age p99 {report['input_age_ms_p99']:.2f} ms
  solve time p50 {report['solve_ms_p50']:.3f} ms, p99 {report['solve_ms_p99']:.3f} ms, max {report['solve_ms_max']:.3f} ms \
(preparation + feedback); feedback after the tick p50 {report['feedback_ms_p50']:.3f} ms, p99 {report['feedback_ms_p99']:.3f} ms
  scheduling: {report['rt']['sched']}{_faults_line(report)}{_auth_line(report)}
  trace {report['trace']} (candump -L), truth {report['truth']}, plots {report['plots']}/""")
    return 0


def _auth_line(report) -> str:
    auth = report.get("auth")
    if auth is None:
        return ""
    return (f"\n  SecOC profile on: verified samples {auth['verified']}, authentication failures {auth['failures_total']}, "
            f"integrity of the authenticated stream {auth['integrity']}")


def _faults_line(report) -> str:
    if report["faults"] is None:
        return ""
    return (f"\n  faults {report['faults']}: done {report['faults_done']}; FAULT cycles {report['fault_cycles']}, "
            f"gate rejected {report['gate_rejected']}, gate timeouts {report['gate_timeouts']}")
