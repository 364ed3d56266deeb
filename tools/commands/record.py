from tools.commands.common import add_bus_argument


def add_subparser(sub):
    p = sub.add_parser("record", help="record a bus to a candump -L log")
    add_bus_argument(p)
    p.add_argument("-o", "--output", required=True, help="output file; .log = candump -L, .asc, .blf, .csv")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import record
    return record.main(args)
