"""`hil record`: write every frame of a bus to a candump -L log (or any python-can format).

The file is streamed (flushed every second, nothing kept in memory), so an hour of traffic,
about 3 million frames or 140 MB of candump text, costs the recorder no memory.
python-can's Logger picks the writer by extension (.log = candump -L via its canutils
writer, .asc, .blf, .csv...), so `hil analyze` reads our traces and `candump -L vcan0`
traces alike.

A campaign run starts it as `python -m tools.record --bus SPEC -o FILE` (tools.session): the same
recorder without the `hil` CLI's imports of every command, a third of its CPU in a short run.
"""

import signal
import sys
import time

import can

from dbc.bus import BusSpecError, open_bus

FLUSH_S = 1.0          # the trace reaches the file at least this often (wall s)


def _flush(writer) -> None:
    fh = getattr(writer, "file", None)
    if fh is not None:
        fh.flush()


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
            next_flush = time.monotonic() + FLUSH_S
            while not stop and (end is None or time.monotonic() < end):
                msg = bus.recv(0.1)
                if msg is not None:
                    writer.on_message_received(msg)
                    count += 1
                if time.monotonic() >= next_flush:   # streamed: a crash loses at most FLUSH_S of an hour's trace
                    _flush(writer)
                    next_flush += FLUSH_S
    finally:
        bus.shutdown()
    from dbc.realtime import rss_bytes
    print(f"recorded {count} frames to {path} (recorder RSS {rss_bytes() / 2 ** 20:.1f} MB)", file=sys.stderr, flush=True)
    return count


def main(args=None) -> int:
    """`hil record` (args parsed by the CLI) or `python -m tools.record` (parses argv itself)."""
    if args is None or isinstance(args, list):
        import argparse
        parser = argparse.ArgumentParser(prog="python -m tools.record", description=__doc__.splitlines()[0])
        parser.add_argument("--bus", default="auto")
        parser.add_argument("-o", "--output", required=True)
        parser.add_argument("--duration", type=float, default=None)
        args = parser.parse_args(args)
    try:
        record(args.bus, args.output, args.duration)
    except BusSpecError as exc:
        print(f"hil record: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
