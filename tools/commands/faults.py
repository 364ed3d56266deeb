def add_subparser(sub):
    p = sub.add_parser("faults", help="fault gateway between an ECU-side and a plant-side bus",
                       description="Forward frames between two buses through fault rules, per message glob: "
                                   "drop=VEH_*:0.10, burst=VEH_*:10@1s, delay=ECU_*:5ms±2ms (5ms~2ms: normal), "
                                   "dup=VEH_POSE:0.01, reorder=VEH_*:0.01, flip=*:1e-4, silent=VEH_*:2s+0.3s, seed=7; "
                                   "or a TOML file with one table per kind. Details: tools/faults.py.")
    p.add_argument("--ecu-bus", required=True, help="the bus the ECU is on (bus spec)")
    p.add_argument("--plant-bus", required=True, help="the bus the plant (and the recorder) is on")
    p.add_argument("--spec", default="", help="faults: KIND=GLOB:ARG,... or a .toml file (see above)")
    p.add_argument("--seed", type=int, default=None, help="random seed (overrides seed= in the spec; default 0)")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--summary", dest="json_out", default=None, metavar="FILE", help="also write the counts JSON here")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import faults
    return faults.main(args)
