"""`hil keygen` and `hil attack` (issue #12)."""


def add_subparser(sub):
    p = sub.add_parser("keygen", help="make a SecOC key file (random AES-128 key, mode 0600, never inside the repository)")
    p.add_argument("file", help="where to write it, e.g. ~/.config/hil-nmpc/key; give it to ecu/plant with --key-file "
                                "or HIL_SECOC_KEY_FILE")
    p.set_defaults(func=_keygen)
    p = sub.add_parser("attack", help="attacks on live real-time runs (forged, replayed, flooded frames; joins); table, results.json, PNG")
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--secure", action="store_true", help="the SecOC profile on (a fresh key per case; the attacker has none)")
    p.add_argument("--cases", default=None, help="comma-separated subset of the cases")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_attack)
    p = sub.add_parser("secoc-bench", help="what the SecOC profile costs: sign / verify time, added latency per cycle, bus load")
    p.add_argument("--n", type=int, default=2000, help="operations per timed block")
    p.add_argument("--repeat", type=int, default=7, help="timed blocks (the median is reported)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench)


def _keygen(args) -> int:
    from dbc import secoc
    try:
        path = secoc.keygen(args.file)
    except secoc.KeyFileError as exc:
        import sys
        print(f"hil keygen: {exc}", file=sys.stderr)
        return 2
    print(f"key written to {path} (mode 0600); use --key-file {path} or HIL_SECOC_KEY_FILE={path}")
    return 0


def _attack(args) -> int:
    from tools import attack
    return attack.main(args)


def _bench(args) -> int:
    from tools import secoc_bench
    return secoc_bench.main(args)
