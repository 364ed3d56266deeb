"""The 'loopback' bus: a python-can `virtual` bus served to other processes on 127.0.0.1.

The server is python-can-remote's RemoteServer (each websocket client gets its own
virtual-bus instance on one shared channel, so a frame one client sends reaches all
the others). We only add what it lacks: listening on 127.0.0.1 only, a ready line,
and an idle shutdown so an auto-started server stops by itself once the last client
has gone (nothing is left running after a demo or a test).

    python -m dbc.loopback --port 54701 [--idle-exit-s 5]
"""

import argparse
import logging
import socket
import threading
import time

DEFAULT_PORT = 54701
HOST = "127.0.0.1"      # never anything but loopback (docs/can-contract.md §5)


def is_listening(port: int, timeout_s: float = 0.2) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        return sock.connect_ex((HOST, port)) == 0


def serve(port: int = DEFAULT_PORT, idle_exit_s: float | None = 5.0, channel: str = "hil") -> int:
    from can_remote.server import RemoteServer

    from dbc.process import RT_PRIORITY_BUS, set_fifo
    sched = set_fifo(RT_PRIORITY_BUS)
    logging.getLogger("can_remote").setLevel(logging.WARNING)
    logging.getLogger("can").setLevel(logging.WARNING)
    try:
        server = RemoteServer(HOST, port, interface="virtual", channel=channel, receive_own_messages=False)
    except OSError as exc:
        print(f"loopback bus: cannot listen on {HOST}:{port}: {exc.strerror}; another server may own the port", flush=True)
        return 1
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True)
    thread.start()
    print(f"loopback bus ready on ws://{HOST}:{port}/ ({sched})", flush=True)
    idle_since = time.monotonic()
    seen_client = False
    try:
        while True:
            time.sleep(0.2)
            if server.clients:
                seen_client = True
                idle_since = time.monotonic()
            elif idle_exit_s is not None and time.monotonic() - idle_since > (idle_exit_s if seen_client else max(idle_exit_s, 30.0)):
                break
    except KeyboardInterrupt:
        pass
    server.shutdown()
    server.server_close()
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dbc.loopback", description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=DEFAULT_PORT)
    parser.add_argument("--idle-exit-s", type=float, default=5.0,
                        help="stop this many seconds after the last client left (negative: never)")
    args = parser.parse_args(argv)
    return serve(args.port, None if args.idle_exit_s < 0 else args.idle_exit_s)


if __name__ == "__main__":
    raise SystemExit(main())
