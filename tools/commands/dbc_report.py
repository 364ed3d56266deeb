def add_subparser(sub):
    p = sub.add_parser("dbc-report", help="DBC messages, cycle times, bus load at 500 kbit/s")
    p.add_argument("--dbc", default=None)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import dbc_report
    return dbc_report.main(args)
