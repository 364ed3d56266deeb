from tools.commands.common import add_controller_argument, add_scenario_argument


def add_subparser(sub):
    p = sub.add_parser("bench", help="closed-loop solve times and KPIs (one process, no bus)")
    add_controller_argument(p)
    add_scenario_argument(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import closed_loop
    return closed_loop.main(args)
