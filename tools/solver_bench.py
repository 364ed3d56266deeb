"""`hil solver-bench`: the generated solver alone, replayed on a recorded closed-loop sequence.

1. Record: the controller closes the loop against the plant model in one process (the same
   deterministic sequence a lockstep run gives: one solve per 35 ms cycle, tools/closed_loop.py).
   Per cycle the inputs of the C solver are kept: the snapshot's measurement vector (from which
   the generated `online` function writes x_0 and p), the warm start w0 the preparation
   linearises at, and the step dw that came out.
2. Replay the sequence through the library's C functions in two regimes: back to back (warm
   caches) and with 35 ms of sleep between solves (as in the ECU, where other processes run in
   between and evict the solver's code and data). Each solve is timed by phase:
     prep      `prep`: linearisation, cost Hessian and gradient, constraint rows (before the tick)
     feedback  `online_x0` for the tick's x_0 (the preparation's snapshot), the x_0 bounds, and `qp` (after the
               tick), one C call (ecu/codegen_feedback.py) as in the ECU
     qp        the QP inside it, by the QP's own clock (ecu/codegen_patch.py patch 10), the sum of
       qp_in     the data conversion into HPIPM (gathers, box compaction, HPIPM's packing)
       ipm       HPIPM's interior-point iterations
       qp_out    the conversion of the solution back
     solve     prep + feedback
   and its step is compared with the recorded one (max |dw - dw_recorded|): a faster solver
   must give the same solutions.
3. With --primed, a third regime: 35 ms apart, and right before each timed solve an untimed one
   of the same step. It splits the cold penalty: what remains with the solver's code and data
   just used (the machine's own wake-up after the sleep) against what priming takes away (the
   caches). A diagnostic only: the ECU does not solve twice.
4. With --spun, a fourth: 35 ms apart, the gap spent spinning on the clock instead of sleeping
   (the core never idles, the solver's code and data are not touched). Against the sleeping
   regime it shows what of the cold penalty is the machine's idle itself: on a VM the host runs
   others on the core while the guest sleeps, and the solve after it pays for that. A diagnostic
   too: the ECU sleeps between cycles (ecu/scheduler.py), it does not hold a core.
5. With --polled, a fifth: 35 ms apart, slept, on one CPU that the idle poller of `ecu run
   --idle-poll` keeps from halting (dbc/idle_poll.py: a SCHED_IDLE spinner, which the solve
   preempts at once). The bench is pinned to that CPU for it, as the ECU's SCHED_FIFO threads stay
   on theirs: a SCHED_OTHER thread woken next to pollers is placed on any CPU that runs only one,
   and a solve on another core than the last meets cold caches again. It is the cold regime of an
   ECU that keeps its CPUs from halting.

Only the C calls are timed (time.perf_counter around each foreign call, as the ECU does).
On a shared machine a solve the scheduler interrupts takes a time slice of someone else's
(4-5 ms here, load 3-6 on 2 cores): each regime counts its solves with an involuntary context
switch in them (`{regime}_preempted_solves`, getrusage of the thread), so a figure can be told
apart from the load it met.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import sys
import time
from dataclasses import dataclass

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from dbc import limits  # noqa: E402
from dbc.idle_poll import IdlePoller  # noqa: E402

PHASES = ("solve", "prep", "feedback", "qp")
QP_SPLIT = ("qp_in", "ipm", "qp_out")    # inside qp, ours only (the module docstring)
REGIMES = {"warm": 0.0, "cold": limits.ECU_CYCLE_S}   # sleep between solves [s]
# the diagnostic regimes, all 35 ms apart (module docstring, 3-5): replay's arguments, and what runs around it
DIAGNOSTICS = {"primed": (dict(primed=True, desc="primed (35 ms apart, solved twice)"), contextlib.nullcontext),
               "spun": (dict(spin=True, desc="spun (35 ms apart, spinning)"), contextlib.nullcontext),
               "polled": (dict(desc="polled (35 ms apart, next to an idle poller)"), lambda: _polled_cpu())}


@dataclass
class Step:
    meas: np.ndarray      # measurement vector of the snapshot (ecu.online.measurement)
    w0: np.ndarray        # linearisation point (the shifted warm start with x_0 in front)
    dw: np.ndarray        # the step the closed loop got


def record(controller_name: str, scenario: str = "nominal", controller=None, progress: bool = True) -> tuple:
    """Close the loop against the plant model; returns (controller, [Step, ...])."""
    from ecu.controller import Controller
    from tools.closed_loop import _load_plant
    sim, info = _load_plant(scenario)
    ctrl = controller or Controller.load(controller_name, build_if_missing=True, progress=progress)
    ctrl.warm_up()
    c = ctrl._c            # the bound C library (ecu.csolver.SolverLibrary): the bench drives it directly
    steps, since_ok = [], 0
    for k in range(int(round(info.duration_s / limits.ECU_CYCLE_S))):
        st = sim.measurement(k)
        res = ctrl.solve(st, info)
        steps.append(Step(c.meas.copy(), c.w0.copy(), c.dw.copy()))
        since_ok = 0 if res.ok else since_ok + 1
        if ctrl.has_plan:
            angle, tb = ctrl.command(steps_ahead=1 + since_ok)
        else:
            angle, tb = st.road_wheel_angle_rad, (0.0, 0.0, 0.0, 0.0)
        sim.set_command(angle, tb)
        sim.advance(limits.ECU_CYCLE_S)
    return ctrl, steps


def involuntary_switches() -> int:
    """The calling thread's involuntary context switches so far (preemptions)."""
    return resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw


def _solve(c, i: int, step: Step) -> tuple[dict, int, int]:
    """The C calls of recorded step i as the ECU makes them, each timed: (phase times [ms] and
    preempted 0/1, the QP's return code, its IPM iterations)."""
    c.meas[:] = step.meas
    if c.online():                  # the preparation's x_0 and p from the snapshot (not timed:
        raise RuntimeError(f"step {i}: online() failed")   # the ECU does it before the prep)
    c.w0[:] = step.w0
    switches = involuntary_switches()
    rc_prep, prep_s = c.run_prep()
    # the preparation's own snapshot: x_0 alone, pinned, the QP (Controller._feedback)
    rc_qp, _, iterations, feedback_s = c.run_feedback_x0()
    preempted = involuntary_switches() != switches
    if rc_prep:
        raise RuntimeError(f"step {i}: prep rc {rc_prep}")
    qp_in, ipm, qp_out = c.read_qp_phase_times()
    prep_ms, feedback_ms = prep_s * 1e3, feedback_s * 1e3
    times = {"prep": prep_ms, "qp": qp_in + ipm + qp_out, "feedback": feedback_ms, "solve": prep_ms + feedback_ms,
             "qp_in": qp_in, "ipm": ipm, "qp_out": qp_out, "preempted": preempted}
    return times, rc_qp, iterations


def solve_step(ctrl, i: int, step: Step, gap_s: float, primed: bool = False, spin: bool = False) -> tuple[dict, int, float]:
    """One recorded step again: (phase times [ms] and preempted 0/1, QP iterations, max |dw - recorded|).
    `primed`: the same calls once before, their result unused; `spin`: the gap spent spinning, not
    sleeping (module docstring, 3 and 4)."""
    c = ctrl._c
    if gap_s > 0 and spin:
        end = time.perf_counter() + gap_s
        while time.perf_counter() < end:
            pass
    elif gap_s > 0:
        time.sleep(gap_s)
    if primed:
        _solve(c, i, step)
    times, rc_qp, iterations = _solve(c, i, step)
    diff = float(np.max(np.abs(c.dw - step.dw))) if rc_qp == 0 else float("inf")
    return times, iterations, diff


def replay(ctrl, steps: list[Step], gap_s: float, other=None, progress: bool = False, desc: str = "replay",
           primed: bool = False, spin: bool = False) -> dict:
    """Solve every recorded step again; per-phase times [ms], QP iterations, solution error.
    `other(i, gap_s)`, if given, is another solver's step i, run interleaved with ours (the
    order alternating step by step), so that both meet the same load."""
    times = {phase: np.empty(len(steps)) for phase in PHASES + QP_SPLIT}
    qp_iterations = np.empty(len(steps), dtype=int)
    preempted = np.zeros(len(steps), dtype=bool)
    max_diff = 0.0
    from tqdm import tqdm
    for i, step in enumerate(tqdm(steps, desc=desc, unit="solve", file=sys.stderr, disable=not progress, leave=False)):
        if other is not None and i % 2 == 0:
            other(i, gap_s)
        t, qp_iterations[i], diff = solve_step(ctrl, i, step, gap_s, primed, spin)
        if other is not None and i % 2 == 1:
            other(i, gap_s)
        for phase in times:
            times[phase][i] = t[phase]
        preempted[i] = t["preempted"]
        max_diff = max(max_diff, diff)
    return {"times_ms": times, "qp_iterations": qp_iterations, "max_solution_diff": max_diff, "preempted": preempted}


def summarise(out: dict, prefix: str, times: dict) -> None:
    """p50, p99 and max of each phase in `times` into out[f'{prefix}{phase}_ms_{stat}']."""
    for phase in (p for p in PHASES + QP_SPLIT if p in times):
        t = times[phase]
        for stat, value in (("p50", np.percentile(t, 50)), ("p99", np.percentile(t, 99)), ("max", t.max())):
            out[f"{prefix}{phase}_ms_{stat}"] = round(float(value), 4)


def save(path, steps: list[Step]) -> None:
    """Keep a recorded sequence (npz), e.g. to check a changed solver against today's solutions."""
    np.savez_compressed(path, meas=np.array([s.meas for s in steps]), w0=np.array([s.w0 for s in steps]),
                        dw=np.array([s.dw for s in steps]))


def load(path, ctrl) -> list[Step]:
    """A sequence saved by save(); refused in one line if it is of another problem size."""
    with np.load(path) as z:
        meas, w0, dw = z["meas"], z["w0"], z["dw"]
    nw = ctrl._c.w0.size
    if w0.shape[1:] != (nw,) or dw.shape != w0.shape or meas.shape[1:] != ctrl._c.meas.shape:
        raise ValueError(f"{path}: a recording of another problem ({w0.shape[1:]} variables, this solver has {nw})")
    return [Step(m, w, d) for m, w, d in zip(meas, w0, dw)]


def bench(controller_name: str = "planar", scenario: str = "nominal", controller=None, progress: bool = True,
          reference=None, save_to=None, max_steps: int | None = None, against: str | None = None,
          diagnostics=()) -> tuple[dict, dict]:
    """Record once (or load `reference`), replay in both regimes; the figures as a flat dict
    (see module docstring) and the per-solve times per regime. against="acados": the same
    OCP built with acados (tools/acados_bench.py) replayed interleaved, with the ratios.
    `diagnostics`: names of DIAGNOSTICS regimes to run as well, ours alone."""
    if reference is not None:
        from ecu.controller import Controller
        ctrl = controller or Controller.load(controller_name, build_if_missing=True, progress=progress)
        ctrl.warm_up()
        steps = load(reference, ctrl)
    else:
        ctrl, steps = record(controller_name, scenario, controller, progress)
    steps = steps[:max_steps] if max_steps else steps
    if save_to is not None:
        save(save_to, steps)
    out = {"controller": controller_name, "scenario": scenario, "solves": len(steps)}
    series = {}
    rival = None
    if against == "acados":
        from tools.acados_bench import AcadosRival
        rival = AcadosRival(ctrl, steps, progress=progress)
    try:
        for regime, gap in REGIMES.items():
            r = replay(ctrl, steps, gap, other=rival.solve if rival else None, progress=progress,
                       desc=f"{regime} ({'35 ms apart' if gap else 'back to back'})")
            series[regime] = r["times_ms"]
            summarise(out, f"{regime}_", r["times_ms"])
            out["qp_iterations_p50"] = float(np.median(r["qp_iterations"]))
            out["qp_iterations_max"] = int(r["qp_iterations"].max())
            out["max_solution_diff"] = max(out.get("max_solution_diff", 0.0), r["max_solution_diff"])
            out[f"{regime}_preempted_solves"] = int(r["preempted"].sum())
            if rival is not None:
                series[f"acados {regime}"] = rival.take(out, regime)
        for regime in (d for d in DIAGNOSTICS if d in diagnostics):
            how, around = DIAGNOSTICS[regime]
            with around():
                r = replay(ctrl, steps, REGIMES["cold"], progress=progress, **how)
            series[regime] = r["times_ms"]
            summarise(out, f"{regime}_", r["times_ms"])
            out["max_solution_diff"] = max(out["max_solution_diff"], r["max_solution_diff"])
            out[f"{regime}_preempted_solves"] = int(r["preempted"].sum())
    finally:
        if rival is not None:
            rival.close()
    out["qp_direct_fill"] = ctrl._c.direct_fill_state() == 2     # the replays' QP data conversion (ecu/codegen_direct.py)
    return out, series


@contextlib.contextmanager
def _polled_cpu():
    """This process pinned to one of its CPUs, an idle poller on that CPU (module docstring, 5)."""
    cpus = os.sched_getaffinity(0)
    cpu = min(cpus)
    os.sched_setaffinity(0, {cpu})
    try:
        with IdlePoller([cpu]):
            yield cpu
    finally:
        os.sched_setaffinity(0, cpus)


def plot(series: dict, path) -> str:
    from tools import plots
    return str(plots.solver_phases(path, series, PHASES))


def format_table(r: dict) -> str:
    lines = [f"solver-bench {r['controller']} on {r['scenario']}: {r['solves']} recorded solves, "
             f"QP iterations p50 {r['qp_iterations_p50']:g} max {r['qp_iterations_max']}, "
             f"max |dw - recorded| {r['max_solution_diff']:.2e}, QP data "
             + ("filled straight into HPIPM" if r.get("qp_direct_fill") else "by the original conversion"),
             f"{'solver':<8}{'regime':<8}{'phase':<10}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}"]
    for who, prefix in (("project", ""), ("acados", "acados_")):
        if f"{prefix}warm_solve_ms_p50" not in r:
            continue
        for regime in [*REGIMES, *DIAGNOSTICS]:
            if f"{prefix}{regime}_solve_ms_p50" not in r:
                continue
            for phase in (p for p in PHASES + QP_SPLIT if f"{prefix}{regime}_{p}_ms_p50" in r):
                name = phase if phase in PHASES else f" {phase}"        # the qp split, indented
                lines.append(f"{who:<8}{regime:<8}{name:<10}" + "".join(f"{r[f'{prefix}{regime}_{phase}_ms_{s}']:>9.3f}"
                                                                      for s in ("p50", "p99", "max")))
    lines.append("solves preempted (an involuntary context switch inside the timed calls): " + ", ".join(
        f"{who}{regime} {r[f'{prefix}{regime}_preempted_solves']}" for who, prefix in (("", ""), ("acados ", "acados_"))
        for regime in [*REGIMES, *DIAGNOSTICS] if f"{prefix}{regime}_preempted_solves" in r))
    if "ratio_warm_p50" in r:
        lines.append("project / acados, whole solve: " + ", ".join(
            f"{regime} p50 {r[f'ratio_{regime}_p50']:.2f} p99 {r[f'ratio_{regime}_p99']:.2f}" for regime in REGIMES))
        lines.append(f"acados: QP iterations p50 {r['acados_qp_iterations_p50']:g} max {r['acados_qp_iterations_max']}, "
                     f"max |w - project's| {r['acados_max_solution_diff']:.2e} (steering {r['acados_max_steer_diff_rad']:.1e} rad, "
                     f"brake {r['acados_max_brake_diff_nm']:.1f} N m)")
    return "\n".join(lines)


def main(args) -> int:
    from plant.scenario import ScenarioError
    from tools.acados_bench import RivalError
    try:
        r, series = bench(args.controller, args.scenario, reference=args.reference, save_to=args.save,
                          against=getattr(args, "against", None),
                          diagnostics=[d for d in DIAGNOSTICS if getattr(args, d, False)])
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"hil solver-bench: {exc}", file=sys.stderr)
        return 2
    except RivalError as exc:
        print(f"hil solver-bench --against: {exc}", file=sys.stderr)
        return 1
    if args.plot:
        r["plot"] = plot(series, args.plot)
    print(json.dumps(r) if args.json else format_table(r) + (f"\nplot: {r['plot']}" if args.plot else ""))
    return 0
