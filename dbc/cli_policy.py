"""One error policy and the shared options of the command-line programs (`hil`, `ecu`, `plant`).

A domain error (a bus that cannot be opened, a scenario that does not exist, a broken DBC or
trace, a file that is missing) is the user's to fix: it is printed as one line, `prog: what was
wrong and what to do`, and the exit status is 2. `--debug` adds the traceback. Anything else is
a bug and keeps its traceback. Ctrl-C ends with status 130 and no traceback.
"""

from __future__ import annotations

import sys
import traceback

BUS_HELP = "socketcan:vcan0 | loopback[:PORT] | auto (vcan0 if usable, else loopback) | interface=NAME,channel=CH[,bitrate=N]"


def add_bus_argument(parser, default: str = "auto", help_extra: str = "") -> None:
    """The --bus option of every program that opens a bus (dbc.bus.open_bus reads the spec)."""
    parser.add_argument("--bus", default=default, help=BUS_HELP + (f"; {help_extra}" if help_extra else ""))


def add_key_argument(parser) -> None:
    """--key-file: the SecOC profile's key (dbc/secoc.py); without it HIL_SECOC_KEY_FILE, else the profile is off."""
    parser.add_argument("--key-file", default=None, metavar="FILE",
                        help="SecOC-style authentication with this key (`hil keygen FILE`); default: $HIL_SECOC_KEY_FILE, else off")


def configure_security(args) -> bool:
    """Turn this process's SecOC profile on or off from --key-file / HIL_SECOC_KEY_FILE; True when on."""
    from dbc import secoc
    key = secoc.key_from(getattr(args, "key_file", None))
    secoc.configure(key)
    return key is not None


def add_debug_argument(parser) -> None:
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error, not only its line")


def one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    if isinstance(exc, OSError) and exc.filename is not None:
        text = f"{exc.strerror or text}: {exc.filename}"
    return (text.splitlines() or [type(exc).__name__])[0]


def dispatch(prog: str, parser, argv, domain_errors: tuple[type[BaseException], ...], before=None) -> int:
    """The main() of the ecu, plant and hil commands: parse `argv`; no command prints the help
    (status 2); else `before()` (a check that raises a domain error, e.g. the calibration) and the
    command, both under the policy of `run`."""
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if before is not None:
        command = args.func

        def checked(a):
            before()
            return command(a)
        args.func = checked
    return run(f"{prog} {args.command}", args, domain_errors)


def run(prog: str, args, domain_errors: tuple[type[BaseException], ...]) -> int:
    """Run `args.func(args)` under the policy; returns the exit status."""
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:             # `hil analyze ... | head`: the reader has what it wanted
        sys.stderr.close()
        return 0
    except domain_errors as exc:
        if getattr(args, "debug", False):
            traceback.print_exc()
        print(f"{prog}: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
