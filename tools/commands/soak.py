from tools.commands.common import add_bus_argument, add_controller_argument


def add_subparser(sub):
    p = sub.add_parser("soak", help="the endurance run: the track for --duration s with the recorder; drift, wraps, growth")
    add_bus_argument(p)
    add_controller_argument(p)
    p.add_argument("--duration", type=float, default=3600.0, metavar="S", help="simulated seconds of the track (default 3600)")
    p.add_argument("--scenario", default="track", help="a track scenario (with a [track] table); default: track")
    p.add_argument("-o", "--output", default="out/soak", help="directory for trace, summaries, soak.json, plots")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--lockstep", action="store_true", help="as fast as the CPU allows instead of real time (no timing figures)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import soak
    return soak.main(args)
