def add_subparser(sub):
    p = sub.add_parser("campaign", help="run scenario sets x controllers; report.md + results.json")
    p.add_argument("--set", default="all", help="1 | 2 | 3 | 4 | prebrake | 6 | paper-fit | all")
    p.add_argument("--scenarios", default=None, help="comma-separated scenario names or .toml files instead of --set")
    p.add_argument("--controllers", default="planar,nl-bicycle,lin-bicycle")
    p.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import campaign
    return campaign.main(args)
