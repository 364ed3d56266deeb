from tools.commands.common import add_bus_argument, add_controller_argument, add_scenario_argument


def add_subparser(sub):
    p = sub.add_parser("timing-bench", help="repeat the real-time demo; ECU timing figures per run and over runs")
    p.add_argument("--runs", type=int, default=5)
    add_bus_argument(p, default="loopback", help_extra="default loopback, as the ECU targets are set on")
    add_scenario_argument(p)
    add_controller_argument(p)
    p.add_argument("-o", "--output", default="out/timing", metavar="DIR")
    p.add_argument("--ecu-arg", action="append", metavar="ARG",
                   help="pass ARG to `ecu run` (repeatable), e.g. --ecu-arg=--speculate-lead-ms=0")
    p.add_argument("--json", action="store_true")
    p.add_argument("--secure", action="store_true",
                   help="the SecOC-style profile on for ECU and plant (HIL_SECOC_KEY_FILE, else a fresh key for this command)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import timing_bench
    return timing_bench.main(args)
