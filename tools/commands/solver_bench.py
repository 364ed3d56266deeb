from tools.commands.common import add_controller_argument, add_scenario_argument


def add_subparser(sub):
    p = sub.add_parser("solver-bench", help="the C solver replayed on a recorded closed loop, back to back and 35 ms apart")
    add_controller_argument(p)
    add_scenario_argument(p)
    p.add_argument("--plot", default=None, metavar="PNG", help="write box plots of the phase times here")
    p.add_argument("--save", default=None, metavar="NPZ", help="keep the recorded sequence (inputs and solutions)")
    p.add_argument("--reference", default=None, metavar="NPZ",
                   help="replay a sequence saved earlier instead of recording one, and check against its solutions")
    p.add_argument("--against", choices=["acados"], default=None,
                   help="also the same OCP built with acados (its own environment under the build cache, a "
                        "subprocess), interleaved, with the ratios")
    p.add_argument("--primed", action="store_true",
                   help="also a diagnostic regime: 35 ms apart, each timed solve right after an untimed one of the "
                        "same step (what of the cold penalty is the caches, what the machine's wake-up)")
    p.add_argument("--spun", action="store_true",
                   help="also a diagnostic regime: 35 ms apart, the gap spent spinning instead of sleeping (what of "
                        "the cold penalty is the idle core itself)")
    p.add_argument("--polled", action="store_true",
                   help="also 35 ms apart with the idle pollers of `ecu run --idle-poll` on every CPU (the cold "
                        "regime of an ECU that keeps its CPUs from halting)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import solver_bench
    return solver_bench.main(args)
