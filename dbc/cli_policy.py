"""One error policy for the command-line programs (`hil`, `ecu`, `plant`).

A domain error (a bus that cannot be opened, a scenario that does not exist, a broken DBC or
trace, a file that is missing) is the user's to fix: it is printed as one line, `prog: what was
wrong and what to do`, and the exit status is 2. `--debug` adds the traceback. Anything else is
a bug and keeps its traceback. Ctrl-C ends with status 130 and no traceback.
"""

from __future__ import annotations

import sys
import traceback


def add_debug_argument(parser) -> None:
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error, not only its line")


def one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    if isinstance(exc, OSError) and exc.filename is not None:
        text = f"{exc.strerror or text}: {exc.filename}"
    return (text.splitlines() or [type(exc).__name__])[0]


def run(prog: str, args, domain_errors: tuple[type[BaseException], ...]) -> int:
    """Run `args.func(args)` under the policy; returns the exit status."""
    try:
        return int(args.func(args) or 0)
    except domain_errors as exc:
        if getattr(args, "debug", False):
            traceback.print_exc()
        print(f"{prog}: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
