def add_subparser(sub):
    p = sub.add_parser("vcan", help="bring up vcan0 (`hil vcan up`) or say why it cannot (`hil vcan status`)")
    p.add_argument("action", choices=("up", "status"))
    p.add_argument("--channel", default="vcan0", help="SocketCAN interface (default vcan0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from tools import vcan
    return (vcan.main_up if args.action == "up" else vcan.main_status)(args)
