"""`hil soak`: the endurance run. The track (plant/track.py) for a stated duration, in real time,
with plant, ECU and recorder as processes on the bus (tools.session), then the figures that say
whether anything drifted, wrapped wrongly or grew: cycles, deadline misses, fallback cycles,
command-period p99 deviation and latency p99 over the whole run and in its worst minute (the
ECU's per-minute series, ecu/health.py), resident-memory growth of ECU and plant, and the
track's manoeuvres and collisions from the trace (hil analyze). Writes DIR/soak.json (before the
trace analysis too, so an analysis that fails leaves the run's figures) and the plots.
"""

import json
import re
import sys
from pathlib import Path

from tools.analysis.health import worst

GROWTH_FROM_S = 60.0        # memory growth is counted from the end of the first minute (start-up allocations settled)
PLANT_RSS_EVERY_S = 10.0    # plant.process.RSS_EVERY_S
STEAL_MINUTE_MS = 0.0       # a minute with more steal than this was one the VM was preempted in (resolution: a 10 ms clock tick)


def track_file(base: str, duration_s: float, out: Path) -> Path:
    """A copy of the track scenario with the run's duration (the file is the plant's input as is)."""
    from plant.scenario import ScenarioError, _resolve, load_scenario
    sc = load_scenario(base)
    if sc.track is None:
        raise ScenarioError(f"scenario {sc.name} is not a track (no [track] table); `hil soak` runs a track such as 'track'")
    text = _resolve(base).read_text()
    text, n = re.subn(r"(?m)^duration_s\s*=.*$", f"duration_s = {float(duration_s)!r}", text)
    if n != 1:
        raise ScenarioError(f"{sc.name}: expected one duration_s line to set the soak's duration")
    path = out / f"{sc.name}_{int(duration_s)}s.toml"
    path.write_text(text)
    load_scenario(path)                      # checked as the plant will check it
    return path


def _growth(samples_mb, every_s: float):
    if not samples_mb:
        return None
    start = min(int(GROWTH_FROM_S / every_s), len(samples_mb) - 1) if len(samples_mb) * every_s > 2 * GROWTH_FROM_S else 0
    return round(samples_mb[-1] - samples_mb[start], 2)


def _steal(health: list) -> dict:
    """The hypervisor's steal time (ecu/health.py): the run's total, the worst minute, and the
    deadline misses that fell in minutes with more than STEAL_MINUTE_MS of it."""
    rows = [r for r in health if r.get("host_steal_ms") is not None]
    if not rows:
        return {"run": None, "worst_minute": None, "misses_in_steal_minutes": None}
    return {"run": round(sum(r["host_steal_ms"] for r in rows), 1), "worst_minute": max(r["host_steal_ms"] for r in rows),
            "misses_in_steal_minutes": sum(r["deadline_misses"] for r in rows if r["host_steal_ms"] > STEAL_MINUTE_MS)}


def report(run: dict, analysis: dict | None, duration_s: float) -> dict:
    ecu, plant = run["ecu"] or {}, run["plant"] or {}
    health = ecu.get("health") or []
    # full minutes only: the last, partial one is sampled as the ECU stops, after its end-of-run
    # summary (snapshot and gate logs turned into lists, ~1 MB), which is not drift
    ecu_rss = [r["rss_mb"] for r in health if r.get("rss_mb") is not None and not r.get("partial")]
    track = (analysis or {}).get("track") or {}
    return {
        "duration_s": duration_s, "scenario": Path(run["scenario"]).stem, "controller": run["controller"], "bus": run["bus"],
        "mode": "lockstep" if run["lockstep"] else "realtime",
        "cycles": ecu.get("cycles"), "deadline_misses": ecu.get("deadline_misses"),
        "fallback_cycles": ecu.get("fallback_cycles"), "fault_cycles": ecu.get("fault_cycles"),
        "overruns": ecu.get("overruns"), "solver_failures": ecu.get("solver_failures"),
        "period_ms_p99_dev": {"run": ecu.get("period_ms_p99_dev"), "worst_minute": worst(health, "period_ms_p99_dev")},
        "latency_ms_p99": {"run": ecu.get("latency_ms_p99"), "worst_minute": worst(health, "latency_ms_p99")},
        "solve_ms_p99": {"run": ecu.get("solve_ms_p99"), "worst_minute": worst(health, "solve_ms_p99")},
        "deadline_misses_worst_minute": worst(health, "deadline_misses"),
        "host_steal_ms": _steal(health),
        "rss_growth_mb": {"ecu": _growth(ecu_rss, 60.0), "plant": _growth(plant.get("rss_mb"), PLANT_RSS_EVERY_S)},
        "rss_mb_end": {"ecu": ecu_rss[-1] if ecu_rss else None, "plant": (plant.get("rss_mb") or [None])[-1]},
        "collisions": track.get("collisions"), "manoeuvres": track.get("manoeuvres"),
        "dtc_m": track.get("dtc_m"), "overshoot_pct": track.get("overshoot_pct"),
        "rebases": plant.get("rebases"), "plant_overruns": plant.get("overruns"),
        "gate_rejected": (plant.get("gate") or {}).get("rejected_total"),
        "ecu_stopped_at_scenario_end": bool(ecu.get("scenario_ended")), "stop_reason": ecu.get("stop_reason"),
        "plant_error": plant.get("error"), "minutes": len(health),
        "trace": run["trace"], "trace_mb": round(Path(run["trace"]).stat().st_size / 2 ** 20, 1) if Path(run["trace"]).exists() else None,
        "analysis": None if analysis is None else {k: analysis.get(k) for k in (
            "frames", "bad_frames", "lost_frames", "cycles", "deadline_misses", "fallback_cycles", "period_ms_p99_dev",
            "latency_ms_p99", "health_worst", "stalls")},
        "plots": (analysis or {}).get("plots", []),
    }


def soak(duration_s: float, out_dir, bus="auto", scenario="track", controller="planar", lockstep=False,
         plots=True, progress=True, ecu_args=()) -> dict:
    from tqdm import tqdm

    from tools.analyze import analyze
    from tools.demo import pick_bus
    from tools.session import run_session
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = track_file(scenario, duration_s, out)
    if bus == "auto":
        bus = pick_bus()
    bar = tqdm(total=None if lockstep else round(duration_s), unit="s", desc="soak (wall s)", disable=not progress,
               file=sys.stderr, mininterval=1.0)

    def on_poll(elapsed_s):
        step = int(elapsed_s) - bar.n
        if step > 0:
            bar.update(step)

    timeout = duration_s + 300.0 if not lockstep else 4 * duration_s + 300.0
    try:
        run = run_session(bus, str(path), controller, out, lockstep=lockstep, truth=False, plant_timeout_s=timeout,
                          on_poll=on_poll, ecu_args=tuple(ecu_args))
    finally:
        bar.close()
    if run["ecu"] is None or run["plant"] is None:
        raise RuntimeError(f"the soak did not complete; see the logs in {out}/ (plant.txt, ecu.txt)")
    result = report(run, None, duration_s)
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    print(f"hil soak: run done ({result['cycles']} cycles); analysing the trace ({result['trace_mb']} MB) ...",
          file=sys.stderr, flush=True)
    analysis = analyze(run["trace"], plots_dir=str(out / "plots") if plots else None, ecu_summary_path=run["ecu_summary"])
    (out / "analysis.json").write_text(json.dumps(analysis, indent=1))
    result = report(run, analysis, duration_s)
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    return result


def format_report(r: dict) -> str:
    f = lambda v, spec=".3f": "n/a" if v is None else format(v, spec)   # noqa: E731
    return "\n".join([
        f"soak {r['scenario']} {r['duration_s']:g} s ({r['mode']}) with {r['controller']} on {r['bus']}: "
        f"{r['manoeuvres']} manoeuvres, {r['collisions']} collisions, {r['rebases']} re-bases",
        f"  cycles {r['cycles']}, deadline misses {r['deadline_misses']} (worst minute {r['deadline_misses_worst_minute']}), "
        f"fallback cycles {r['fallback_cycles']}, FAULT cycles {r['fault_cycles']}, overruns {r['overruns']}",
        f"  command period p99 |dev| {f(r['period_ms_p99_dev']['run'])} ms (worst minute {f(r['period_ms_p99_dev']['worst_minute'])}), "
        f"latency p99 {f(r['latency_ms_p99']['run'])} ms (worst minute {f(r['latency_ms_p99']['worst_minute'])})",
        f"  RSS growth ECU {f(r['rss_growth_mb']['ecu'], '.2f')} MB, plant {f(r['rss_growth_mb']['plant'], '.2f')} MB; "
        f"DTC min {f((r['dtc_m'] or {}).get('min'))} m, overshoot max {f((r['overshoot_pct'] or {}).get('max'), '.2f')} %",
        f"  host steal {f(r['host_steal_ms']['run'], '.0f')} ms over the run, worst minute {f(r['host_steal_ms']['worst_minute'], '.0f')} ms; "
        f"deadline misses in minutes with steal: {r['host_steal_ms']['misses_in_steal_minutes']}; "
        f"while the plant was stalled too (trace): {((r['analysis'] or {}).get('stalls') or {}).get('with_plant_stall')}",
        f"  trace {r['trace']} ({r['trace_mb']} MB), {r['minutes']} minutes of health; plots: {', '.join(r['plots']) or 'none'}",
    ])


def main(args) -> int:
    from dbc.bus import BusSpecError
    from plant.scenario import ScenarioError
    if args.duration <= 0:
        print(f"hil soak: --duration {args.duration:g} must be > 0 seconds", file=sys.stderr)
        return 2
    try:
        result = soak(args.duration, args.output, args.bus, args.scenario, args.controller, lockstep=args.lockstep,
                      plots=not args.no_plots, progress=not args.no_progress)
    except (BusSpecError, ScenarioError, RuntimeError, ValueError) as exc:
        print(f"hil soak: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2) if args.json else format_report(result))
    return 0
