def add_subparser(sub):
    p = sub.add_parser("analyze", help="timing and control KPIs from a trace")
    p.add_argument("trace", help="candump -L log or any python-can log (.log .asc .blf .csv, .gz)")
    p.add_argument("--dbc", default=None, help="DBC file (default: the project's dbc/hil_nmpc.dbc)")
    p.add_argument("--truth", default=None, help="plant ground-truth CSV for g-g and Kamm-circle KPIs")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", default=None, metavar="DIR", help="write PNG plots to DIR")
    p.add_argument("--ecu-summary", default=None, metavar="FILE",
                   help="the ECU's summary JSON (ecu run --summary): adds its per-minute RSS, CPU time, queue depths")
    p.add_argument("--warmup", type=float, default=0.0, metavar="S",
                   help="leave the first S seconds out of the ECU timing statistics")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="verify the SecOC authenticators with this key: authentication failures and the authenticated "
                        "stream's integrity in 'auth' (default $HIL_SECOC_KEY_FILE)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import analyze
    return analyze.main(args)
