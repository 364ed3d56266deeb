def add_subparser(sub):
    p = sub.add_parser("identify", help="identify the ECU's vehicle model from the plant (proving-ground manoeuvres)")
    p.add_argument("-o", "--output", default="out/identify", metavar="DIR")
    p.add_argument("--install", action="store_true", help="also copy the calibration over ecu/config/vehicle.toml")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import identify
    return identify.main(args)
