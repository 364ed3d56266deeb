"""hil sweep, hil montecarlo, hil limits: many runs on the Dask engine, each with its report."""

from tools.commands.campaign import _engine


def add_subparser(sub):
    p = sub.add_parser("sweep", help="grid over scenario keys x controllers x calibrations; report.md + results.parquet")
    p.add_argument("spec", metavar="SPEC.toml", help="grid spec (example: tools/specs/sweep.toml)")
    _engine(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--keep-traces", action="store_true", help="keep every run's trace (default: failures and worst runs)")
    p.set_defaults(func=_study("sweep"))

    p = sub.add_parser("montecarlo", help="uncertain plant and road: collision probability and DTC distribution")
    p.add_argument("spec", metavar="SPEC.toml", help="distributions (example: tools/specs/montecarlo.toml)")
    p.add_argument("--samples", type=int, default=200, metavar="N", help="samples per controller (default 200)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the draws (default 0)")
    _engine(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--keep-traces", action="store_true", help="keep every run's trace (default: failures and worst runs)")
    p.add_argument("--json", action="store_true", help="print per controller collision_prob, ci95_low, ci95_high, dtc_m_p05")
    p.set_defaults(func=_study("montecarlo"))

    p = sub.add_parser("limits", help="smallest avoiding trigger gap per controller, speed and mu (bisection); heatmaps")
    p.add_argument("--controllers", default="planar,nl-bicycle,lin-bicycle")
    p.add_argument("--speeds", default="60,70,80,90,100,110,120", metavar="KPH,...")
    p.add_argument("--mus", default="0.3,0.4,0.5,0.6,0.7,0.8,0.9,1.0", metavar="MU,...")
    p.add_argument("--gap-max", type=float, default=60.0, metavar="M", help="largest trigger gap searched [m]")
    _engine(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--keep-traces", action="store_true", help="keep every run's trace (default: failed runs only)")
    p.add_argument("--json", action="store_true", help="print wall_s and cells [{controller, speed_kph, mu, min_gap_m}]")
    p.set_defaults(func=_study("limits"))


def _study(name: str):
    def run(args) -> int:
        import importlib
        return importlib.import_module(f"tools.{name}").main(args)
    return run
