"""`ecu`: the controller process and its solver build."""

import argparse
import sys

from dbc.bus import BUS_GIVE_UP_S
from dbc.cli_policy import add_bus_argument, add_debug_argument, add_key_argument, dispatch
from dbc.realtime import RT_PRIORITY_ECU
from ecu.layout import CONTROLLERS
from ecu.runtime import PREFETCH_LEAD_S, SEND_DEADLINE_S, SEND_SLOT_S, SPECULATE_LEAD_S

DESCRIPTION = """Integrated NMPC ECU (steering + four-wheel differential braking), 35 ms cycle.

  run    the ECU process on a bus: receive checks, scheduler, solver, fallback, counters
  build  generate the C solvers with CasADi and compile them (cached by input hash)

The closed-loop bench against the plant model is `hil bench` (tools/): the ECU package does
not import the plant.

Controllers: planar (integrated NMPC, 14 states), nl-bicycle (Dugoff bicycle), lin-bicycle.
"""


def build_parser():
    parser = argparse.ArgumentParser(prog="ecu", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_debug_argument(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("run", help="run the ECU on a bus")
    p.set_defaults(func=_run)
    add_bus_argument(p)
    p.add_argument("--controller", default="planar", choices=CONTROLLERS,
                   help="planar: the integrated NMPC; nl-bicycle, lin-bicycle: the paper's baselines")
    p.add_argument("--lockstep", action="store_true", help="cycle on the plant's samples instead of the wall clock")
    p.add_argument("--summary", default=None, metavar="FILE", help="also write the stop summary JSON here")
    add_key_argument(p)
    p.add_argument("--bus-give-up-s", type=float, default=BUS_GIVE_UP_S, metavar="S",
                   help="a failed bus is reopened with backoff for S seconds, then the ECU stops (summary, rc 1)")
    p.add_argument("--cycles", type=int, default=None,
                   help="stop after this many cycles (default: when the plant announces the end, or SIGINT/SIGTERM)")
    p.add_argument("--stay-after-end", action="store_true",
                   help="keep running when the plant announces the end of its scenario (several scenarios in a row)")
    p.add_argument("--send-deadline-ms", type=float, default=SEND_DEADLINE_S * 1e3, help="new solution due this long after the tick")
    p.add_argument("--send-slot-ms", type=float, default=SEND_SLOT_S * 1e3,
                   help="a solution ready earlier is sent at tick + this (fixed output instant); 0: at once")
    p.add_argument("--time-dilation", type=float, default=1.0, metavar="F",
                   help="stretch the cycle to F x 35 ms of wall time (emulated machines); the plant needs the same F")
    p.add_argument("--prefetch-lead-ms", type=float, default=PREFETCH_LEAD_S * 1e3,
                   help="the RTI preparation phase (linearisation on the latest snapshot) "
                        "this long before each tick (0: off, both phases after the tick)")
    p.add_argument("--speculate-lead-ms", type=float, default=SPECULATE_LEAD_S * 1e3,
                   help="the feedback phase this long before each tick on the latest snapshot, kept if no newer one "
                        "arrives by the tick (0: off; at most the prefetch lead)")
    p.add_argument("--rt-priority", type=int, default=RT_PRIORITY_ECU, help="SCHED_FIFO priority where permitted (0: do not ask)")
    p.add_argument("--cpu", type=int, action="append", default=None, help="pin to this CPU (repeatable)")
    p.add_argument("--idle-poll", action="store_true",
                   help="keep the ECU's CPUs from halting between cycles: one SCHED_IDLE spinner per CPU, which "
                        "any other task preempts (the user-space idle=poll; costs those CPUs' idle time)")
    g = p.add_argument_group("fault injection (test hooks on the real path)")
    g.add_argument("--first-cycle", type=int, default=0, metavar="N",
                   help="bus cycle number of the first cycle (wrap tests: just below 65536)")
    g.add_argument("--counter-start", type=int, default=0, metavar="N",
                   help="add N to every ECU_COUNTERS / solver_failure_count value on the bus (wrap tests: just below 1024)")
    g.add_argument("--inject-delay-ms", type=float, default=0.0, help="add this delay after the solve")
    g.add_argument("--inject-delay-every", type=int, default=0, help="... every N-th solve")
    g.add_argument("--inject-failure-every", type=int, default=0, help="force a solver failure every N-th solve")
    g.add_argument("--inject-start", type=int, default=0, help="first cycle eligible for injection")
    g.add_argument("--inject-count", type=int, default=0, help="inject at most this many times (0: unlimited)")

    p = sub.add_parser("build", help="generate and compile the solvers")
    p.set_defaults(func=_build)
    p.add_argument("controllers", nargs="*", type=_controller, metavar="CONTROLLER",
                   help=f"any of {', '.join(CONTROLLERS)} (default: all)")
    p.add_argument("--force", action="store_true", help="rebuild even if the cache is up to date")
    return parser


def _run(args) -> int:
    """`ecu run`: load the solver, open the bus, run the cycles (ecu.runtime), print the summary."""
    from dbc.bus import BusSpecError, ResilientBus
    from dbc.cli_policy import configure_security
    from dbc.process import emit_summary, stop_on_signals
    from ecu.controller import Controller  # args.controller is one of CONTROLLERS (choices)
    from ecu.runtime import EcuRuntime
    from ecu.worker import Injection
    if configure_security(args):          # the SecOC profile (dbc/secoc.py); off, the default, says nothing
        print("ecu: SecOC profile on", file=sys.stderr, flush=True)
    try:
        controller = Controller.load(args.controller, build_if_missing=True, progress=True)
    except (OSError, RuntimeError) as exc:
        print(f"ecu run: no {args.controller} solver: {str(exc).splitlines()[0]}; run `ecu build {args.controller}` "
              f"where the cache ({exc.filename if isinstance(exc, OSError) and exc.filename else 'HIL_CACHE_DIR'}) is writable",
              file=sys.stderr)
        return 2
    try:
        bus = ResilientBus(args.bus, who="ecu", give_up_s=args.bus_give_up_s)
    except BusSpecError as exc:
        print(f"ecu run: {exc}", file=sys.stderr)
        return 2
    injection = Injection(delay_s=args.inject_delay_ms / 1e3, delay_every=args.inject_delay_every,
                          fail_every=args.inject_failure_every, start=args.inject_start, count=args.inject_count)
    runtime = EcuRuntime(bus, controller, lockstep=args.lockstep, injection=injection,
                         send_deadline_s=args.send_deadline_ms / 1e3, send_slot_s=args.send_slot_ms / 1e3,
                         prefetch_lead_s=args.prefetch_lead_ms / 1e3, speculate_lead_s=args.speculate_lead_ms / 1e3,
                         max_cycles=args.cycles,
                         time_dilation=args.time_dilation, stay_after_end=args.stay_after_end,
                         first_cycle=args.first_cycle, counter_start=args.counter_start)

    stop_on_signals(runtime)
    print(f"ecu: {args.controller} on {args.bus} ({'lockstep' if args.lockstep else 'real time, 35 ms'})",
          file=sys.stderr, flush=True)
    try:
        summary = runtime.run(rt_priority=args.rt_priority, cpus=args.cpu, idle_poll=args.idle_poll)
    finally:
        bus.shutdown()
    emit_summary(summary, args.summary)
    return 1 if summary["stop_reason"] or bus.down else 0


def _controller(name: str) -> str:
    if name not in CONTROLLERS:
        raise argparse.ArgumentTypeError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
    return name


def _build(args) -> int:
    from ecu import codegen
    for name in args.controllers or CONTROLLERS:
        path = codegen.build(name, progress=True, force=args.force)
        print(f"{name}: {path}")
    return 0


def main(argv=None) -> int:
    from dbc.bus import BusSpecError
    from dbc.secoc import KeyFileError
    from ecu.calibration import CalibrationError, check_calibration
    # a bad HIL_ECU_CALIBRATION is one line and status 2 before anything runs
    return dispatch("ecu", build_parser(), argv, (BusSpecError, CalibrationError, KeyFileError, OSError), before=check_calibration)


if __name__ == "__main__":
    sys.exit(main())
