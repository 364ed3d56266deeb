from tools.commands.common import add_bus_argument


def add_subparser(sub):
    p = sub.add_parser("monitor", help="live view of a running ECU and plant on a bus (Ctrl-C ends)")
    add_bus_argument(p)
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import monitor
    return monitor.main(args)
