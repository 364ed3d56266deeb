"""`hil record`: write every frame of a bus to a candump -L log (or any python-can format).

python-can's Logger picks the writer by extension (.log = candump -L via its canutils
writer, .asc, .blf, .csv...), so `hil analyze` reads our traces and `candump -L vcan0`
traces alike.
"""

import signal
import sys
import time

import can

from dbc.bus import BusSpecError, open_bus


def record(bus_spec: str, path: str, duration_s: float | None = None, ready=None) -> int:
    """Record until SIGINT/SIGTERM or `duration_s`; returns the number of frames written."""
    stop = False

    def _stop(signum, frame):
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    bus = open_bus(bus_spec)
    count = 0
    try:
        with can.Logger(path) as writer:
            print(f"recording {bus_spec} to {path}", file=sys.stderr, flush=True)
            if ready:
                ready()
            end = time.monotonic() + duration_s if duration_s else None
            while not stop and (end is None or time.monotonic() < end):
                msg = bus.recv(0.1)
                if msg is not None:
                    writer.on_message_received(msg)
                    count += 1
    finally:
        bus.shutdown()
    print(f"recorded {count} frames to {path}", file=sys.stderr, flush=True)
    return count


def main(args) -> int:
    try:
        record(args.bus, args.output, args.duration)
    except BusSpecError as exc:
        print(f"hil record: {exc}", file=sys.stderr)
        return 2
    return 0
