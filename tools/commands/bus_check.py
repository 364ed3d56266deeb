from tools.commands.common import add_bus_argument


def add_subparser(sub):
    p = sub.add_parser("bus-check", help="round trip of protected frames between two processes")
    add_bus_argument(p)
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import bus_check
    return bus_check.main(args)
