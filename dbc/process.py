"""What every bus process (ECU, plant) does the same way at its edges: SIGINT/SIGTERM are
normal stops, and the stop summary goes to stdout as one JSON line (and to a file). The
real-time settings are dbc.realtime."""

import json
import signal

from dbc.realtime import RT_PRIORITY_BUS, set_fifo  # noqa: F401  (dbc/loopback.py imports them from here)


def stop_on_signals(target) -> None:
    """SIGINT and SIGTERM set `target.stop_requested`; the process's loop ends at its next check."""
    def _stop(signum, frame):
        target.stop_requested = True
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)


def emit_summary(summary: dict, path: str | None = None) -> None:
    text = json.dumps(summary)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")
    print(text, flush=True)
