from tools.commands.common import add_bus_argument, add_controller_argument, add_scenario_argument


def add_subparser(sub):
    p = sub.add_parser("demo", help="run plant, ECU and recorder on a bus in real time and report")
    add_bus_argument(p)
    add_scenario_argument(p)
    add_controller_argument(p)
    p.add_argument("-o", "--output", default="out/demo", help="directory for trace, truth, summaries, plots")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--secure", action="store_true",
                   help="the SecOC-style profile on for ECU and plant (HIL_SECOC_KEY_FILE, else a fresh key for this command)")
    p.add_argument("--faults", default=None, metavar="SPEC",
                   help="run the ECU behind the fault gateway (`hil faults --help`), e.g. drop=VEH_*:0.10")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import demo
    return demo.main(args)
