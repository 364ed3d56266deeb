def add_subparser(sub):
    p = sub.add_parser("fault-campaign", help="the standard fault matrix (real processes, real time); results.json")
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    p.add_argument("--json", action="store_true", help="print results.json instead of the table")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import fault_campaign
    return fault_campaign.main(args)
