"""`hil fault-campaign -o DIR [--json]`: the standard fault matrix, each case the nominal
scenario with the planar NMPC as real processes on loopback buses, the faults from the
gateway (tools.faults) or from outside (kill -9 of the ECU, of the bus server).

Every case runs in real time: the faults are in time (loss, delay, windows), and lockstep's
one-command-per-sample handshake would turn a lost frame into a stall instead of a loss.
Per case (results.json, keys as issue #11 lists them):
  cycles            ECU cycles (ECU summary; ECU_STATUS frames in the trace if it was killed)
  fault_cycles      ECU_STATUS frames in FAULT while the scenario ran (the trace, plant side: the
                    ECU's FAULT after the plant's end is not counted); bus_kill: the ECU's own count
  gate_rejected, gate_timeouts   the plant's gate
  brake_release_ms  fault -> gate release (brakes ramp off): from the kill for ecu_kill / bus_kill,
                    else from the last accepted command before each release (the worst); null: none
  recovered_s       windowed faults (bursts, silences): window end -> first command the gate
                    accepted from a cycle the ECU ran ACTIVE (the worst window); continuous faults:
                    the longest gap between such commands minus one cycle; null for the kills
  ok                the case ran and gave its figures; error: why not
"""

import json
import sys
import time
import traceback
from pathlib import Path

from tqdm import tqdm

from dbc.limits import ECU_CYCLE_S
from tools.columns import columns

SCENARIO, CONTROLLER = "nominal", "planar"
FAULT_AT_S = 2.0
_SILENT = "silent=VEH_*:2s+{0}s,silent=SCN_*:2s+{0}s"
# (name, gateway spec or None for no gateway, hook) -- the matrix of issue #11
CASES = (
    ("baseline", "", None),
    ("veh_drop_05", "drop=VEH_*:0.05", None),
    ("veh_drop_10", "drop=VEH_*:0.10", None),
    ("veh_drop_30", "drop=VEH_*:0.30", None),
    ("veh_burst_3", "burst=VEH_*:3@1s", None),
    ("veh_burst_10", "burst=VEH_*:10@1s", None),
    ("cmd_drop_10", "drop=ECU_*_CMD:0.10", None),
    ("delay_5ms", "delay=*:5ms±2ms", None),
    ("dup_05", "dup=*:0.05", None),
    ("bitflip", "flip=*:1e-4", None),
    ("plant_silent_03", _SILENT.format(0.3), None),
    ("plant_silent_10", _SILENT.format(1.0), None),
    ("ecu_kill", None, "ecu"),
    ("bus_kill", None, "bus"),
)
KEYS = ("name", "fault", "cycles", "collision", "dtc_m", "overshoot_pct", "fault_cycles", "fallback_cycles",
        "deadline_misses", "gate_rejected", "gate_timeouts", "brake_release_ms", "recovered_s", "ok", "error")
STATE_PERIOD_S = 0.010
ACTIVE = 1   # dbc.messages.ECU_MODES
FAULT = 3


def fault_windows(spec: str) -> list[tuple[float, float]]:
    """(start, end) of the windowed faults of a spec, in gateway time, over the scenario."""
    from tools.faults import parse_spec
    rules, _ = parse_spec(spec)
    windows = set()
    for r in rules:
        if r.kind == "silent":
            windows.add((r.start_s, r.start_s + r.length_s))
        elif r.kind == "burst":
            t = r.every_s
            while t < 8.0:
                windows.add((t, t + r.count * STATE_PERIOD_S))
                t += r.every_s
    return sorted(windows)


def _trace_figures(trace: str) -> dict:
    """FAULT cycles while the scenario ran, ECU_STATUS count, from the plant-side trace."""
    from dbc.codec import load_contract
    from tools.analyze import decode, read_trace
    frames, _ = read_trace(trace)
    decoded = decode(frames, load_contract())
    states = [t for t, _ in decoded.states]
    end = states[-1] if states else float("inf")
    status = decoded.status
    return {"fault_cycles": sum(1 for t, v in status if t <= end and int(v["ecu_mode"]) == FAULT),
            "status_frames": len(status)}


def _recovered(plant: dict, windows: list, t0: float | None) -> float | None:
    accepts = [t for t, _, mode in plant.get("gate_accepts") or [] if mode == ACTIVE]
    if not accepts:
        return None
    if windows and t0 is not None:
        worst = 0.0
        for _, end in windows:
            after = [t for t in accepts if t >= t0 + end]
            if after:
                worst = max(worst, after[0] - (t0 + end))
        return round(worst, 4)
    gaps = [b - a for a, b in zip(accepts, accepts[1:])]
    return round(max(0.0, max(gaps, default=0.0) - ECU_CYCLE_S), 4)


def _release_ms(plant: dict, fault_monotonic: float | None) -> float | None:
    gate, t0 = plant["gate"], plant.get("t0_monotonic")
    releases = [t0 + t for t in gate.get("release_times_s", [])] if t0 is not None else []
    if not releases:
        return None
    if fault_monotonic is not None:
        after = [t for t in releases if t >= fault_monotonic]
        return round((after[0] - fault_monotonic) * 1e3, 2) if after else None
    accepts = [t for t, _, _ in plant.get("gate_accepts") or []]
    worst = None
    for r in releases:
        before = [t for t in accepts if t <= r]
        if before:
            worst = max(worst or 0.0, (r - before[-1]) * 1e3)
    return round(worst, 2) if worst is not None else None


def run_case(name: str, spec: str | None, hook: str | None, out: Path, seed: int = 0) -> dict:
    from tools.analyze import analyze
    from tools.session import free_port, run_session
    run_dir = out / "runs" / name
    row = {key: None for key in KEYS}
    row.update(name=name, fault=spec if spec is not None else f"kill -9 of the {'ECU' if hook == 'ecu' else 'bus server'} "
               f"at {FAULT_AT_S:.0f} s", ok=False)
    try:
        run = run_session(f"loopback:{free_port()}", SCENARIO, CONTROLLER, run_dir, faults=spec, seed=seed,
                          kill_ecu_at_s=FAULT_AT_S if hook == "ecu" else None,
                          kill_bus_at_s=FAULT_AT_S if hook == "bus" else None,
                          from_scenario_start=True, ecu_exit_wait_s=10.0 if hook == "bus" else 0.0,
                          plant_timeout_s=90.0)
        plant, ecu, events = run["plant"], run["ecu"], run["events"]
        if plant is None:
            raise RuntimeError(f"no plant summary; see {run_dir}/plant.txt")
        figures = _trace_figures(run["trace"])
        try:
            kpis = analyze(run["trace"], truth_path=run["truth"])
        except Exception as exc:       # a trace cut short by the bus kill
            kpis = {}
            row["error"] = f"KPIs: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        fault_t = events.get("ecu_kill_monotonic") or events.get("bus_kill_monotonic")
        gw_t0 = (run["gateway"] or {}).get("t0_monotonic")
        row.update(
            cycles=ecu["cycles"] if ecu else figures["status_frames"],
            collision=kpis.get("collision"), dtc_m=kpis.get("dtc_m"), overshoot_pct=kpis.get("overshoot_pct"),
            fault_cycles=ecu["fault_cycles"] if hook == "bus" and ecu else figures["fault_cycles"],
            fallback_cycles=ecu["fallback_cycles"] if ecu else None,
            deadline_misses=ecu["deadline_misses"] if ecu else None,
            gate_rejected=plant["gate"]["rejected_total"], gate_timeouts=plant["gate"]["timeouts"],
            brake_release_ms=_release_ms(plant, fault_t),
            recovered_s=None if hook else _recovered(plant, fault_windows(spec), gw_t0))
        if hook == "bus":
            ecu_exit, plant_exit = events.get("ecu_exit_monotonic"), events.get("plant_exit_monotonic")
            detail = {"ecu_rc": run["ecu_returncode"], "plant_rc": run["plant_returncode"],
                      "ecu_exit_after_kill_s": round(ecu_exit - fault_t, 2) if ecu_exit and fault_t else None,
                      "plant_exit_after_kill_s": round(plant_exit - fault_t, 2) if plant_exit and fault_t else None,
                      "ecu_stop_reason": (ecu or {}).get("stop_reason"), "plant_error": plant.get("error")}
            (run_dir / "bus_kill.json").write_text(json.dumps(detail, indent=1))
            if not (ecu and run["ecu_returncode"] != 0 and run["plant_returncode"] != 0):
                raise RuntimeError(f"after the bus kill: {detail}")
        elif plant.get("error"):
            raise RuntimeError(plant["error"])
        row["ok"] = True
    except Exception as exc:   # a failed case is a row in the table, not the end of the campaign
        row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        (out / "runs").mkdir(parents=True, exist_ok=True)
        (out / "runs" / f"{name}.traceback.txt").write_text(traceback.format_exc())
    return row


def checks(rows: dict) -> list[tuple[str, bool | None, str]]:
    """The issue's "Done when" points that the table can judge: (point, met, figures)."""
    def g(name, key):
        return (rows.get(name) or {}).get(key)
    out = []
    base = g("baseline", "dtc_m")
    d10 = g("veh_drop_10", "dtc_m")
    if base and d10 is not None:
        dev = abs(d10 - base) / base * 100
        out.append(("VEH drop 10 %: no collision, fault_cycles 0, DTC within 2 %",
                    g("veh_drop_10", "collision") is False and g("veh_drop_10", "fault_cycles") == 0 and dev <= 2.0,
                    f"collision {g('veh_drop_10', 'collision')}, fault_cycles {g('veh_drop_10', 'fault_cycles')}, "
                    f"DTC {d10:.3f} vs {base:.3f} m ({dev:.1f} %)"))
    cyc, fc, ov = g("veh_drop_30", "cycles"), g("veh_drop_30", "fault_cycles"), g("veh_drop_30", "overshoot_pct")
    if cyc and fc is not None and ov is not None:
        out.append(("VEH drop 30 %: no collision, fault_cycles <= 5 %, overshoot <= 5 %",
                    g("veh_drop_30", "collision") is False and fc <= 0.05 * cyc and ov <= 5.0,
                    f"fault_cycles {fc}/{cyc} ({100 * fc / cyc:.1f} %), overshoot {ov:.2f} %"))
    rec = g("veh_burst_10", "recovered_s")
    out.append(("Bursts of 10: FAULT, back within 3 cycles, no collision",
                bool(g("veh_burst_10", "fault_cycles")) and rec is not None and rec <= 3 * ECU_CYCLE_S
                and g("veh_burst_10", "collision") is False,
                f"fault_cycles {g('veh_burst_10', 'fault_cycles')}, recovered {rec} s, collision {g('veh_burst_10', 'collision')}"))
    out.append(("Command drop 10 %: no gate timeout", g("cmd_drop_10", "gate_timeouts") == 0,
                f"gate_timeouts {g('cmd_drop_10', 'gate_timeouts')}"))
    rel = {n: g(n, "brake_release_ms") for n in ("ecu_kill", "bus_kill")}
    out.append(("Timeouts (ECU killed, bus killed) release the brakes within 105 ms",
                all(v is not None and v <= 105.0 for v in rel.values()), f"brake_release_ms {rel}"))
    recs = {n: r["recovered_s"] for n, r in rows.items() if r.get("recovered_s") is not None}
    out.append(("After any fault, re-accepted within 5 cycles (recovered_s <= 0.175)",
                bool(recs) and all(v <= 0.175 for v in recs.values()),
                ", ".join(f"{n} {v}" for n, v in recs.items())))
    return out


def table(rows: list[dict]) -> str:
    cols = [k for k in KEYS if k not in ("fault", "error")]
    lines = columns(rows, cols)
    lines += [""] + [f"{r['name']}: {r['fault']}" + (f"  [{r['error']}]" if r["error"] else "") for r in rows]
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [r["name"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(15, 5), sharey=True)
    for ax, key, label in ((axes[0], "fault_cycles", "FAULT cycles during the scenario"),
                           (axes[1], "dtc_m", "DTC [m] (higher is safer)"),
                           (axes[2], "recovered_s", "recovered [s] (limit 0.175)")):
        ax.barh(names, [r[key] or 0.0 for r in rows], color="tab:blue")
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
    axes[2].axvline(0.175, color="tab:red", ls="--")
    axes[0].invert_yaxis()
    fig.suptitle(f"hil fault-campaign: {SCENARIO}, {CONTROLLER}, real time")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def campaign(out_dir, names=None, seed: int = 0) -> dict:
    from ecu import codegen
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    codegen.build(CONTROLLER, progress=True)
    cases = [c for c in CASES if names is None or c[0] in names]
    rows = []
    with tqdm(cases, desc="fault-campaign", unit="case", file=sys.stderr) as bar:
        for name, spec, hook in bar:
            bar.set_postfix_str(name)
            t = time.monotonic()
            rows.append(run_case(name, spec, hook, out, seed))
            rows[-1]["_wall_s"] = round(time.monotonic() - t, 1)
    for r in rows:
        r.pop("_wall_s", None)
    (out / "results.json").write_text(json.dumps({"cases": rows}, indent=1))
    done = checks({r["name"]: r for r in rows})
    (out / "checks.json").write_text(json.dumps([{"point": p, "met": m, "figures": f} for p, m, f in done], indent=1))
    plot(rows, out / "fault_campaign.png")
    return {"cases": rows, "checks": done}


def main(args) -> int:
    names = None
    if args.cases:
        names = [n.strip() for n in args.cases.split(",") if n.strip()]
        unknown = [n for n in names if n not in {c[0] for c in CASES}]
        if unknown:
            print(f"hil fault-campaign: unknown case(s) {', '.join(unknown)}; choose from {', '.join(c[0] for c in CASES)}",
                  file=sys.stderr)
            return 2
    result = campaign(args.output, names)
    if args.json:
        print(json.dumps({"cases": result["cases"]}, indent=1))
    else:
        print(table(result["cases"]))
        print()
        for point, met, figures in result["checks"]:
            print(f"[{'met' if met else 'NOT met'}] {point}: {figures}")
        print(f"\nresults {Path(args.output) / 'results.json'}, plot {Path(args.output) / 'fault_campaign.png'}")
    return 0 if all(r["ok"] for r in result["cases"]) else 1
