def add_subparser(sub):
    p = sub.add_parser("campaign", help="run scenario sets x controllers on Dask; report.md, results.json, results.parquet")
    p.add_argument("--set", default="all",
                   help="1 | 2 | 3 | 4 | prebrake | 6 | paper-fit | all (the paper's sets, 72 runs) | everything")
    p.add_argument("--scenarios", default=None, help="comma-separated scenario names or .toml files instead of --set")
    p.add_argument("--controllers", default="planar,nl-bicycle,lin-bicycle")
    p.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    p.add_argument("--faults", default=None, metavar="SPEC",
                   help="every run behind the fault gateway (`hil faults --help`), e.g. drop=VEH_*:0.10")
    _engine(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--secure", action="store_true",
                   help="the SecOC-style profile on for ECU and plant (HIL_SECOC_KEY_FILE, else a fresh key for this command)")
    p.add_argument("--json", action="store_true", help="print runs, failed, wall_s, runs_per_s, workers, results, table")
    p.set_defaults(func=_run)


def _engine(p):
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="submit to an existing Dask scheduler instead of starting a LocalCluster")


def _run(args) -> int:
    from tools import campaign
    return campaign.main(args)
