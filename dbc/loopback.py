"""The 'loopback' bus: one CAN bus shared by processes on 127.0.0.1 over WebSockets.

The server is python-can-remote's RemoteServer (HTTP upgrade, wire format; its RemoteBus is
the client), with a relay of our own on the hot path (dbc.relay): a frame one client sends
reaches all the others as it came, stamped with the bus time. We add what it lacks: listening on 127.0.0.1 only, a ready line, an idle
shutdown so an auto-started server stops by itself once the last client has gone
(nothing is left running after a demo or a test), and that the bus is ours alone
(GuardedServer): no web UI (python-can-remote serves one at GET /), no WebSocket upgrade
that carries a browser Origin (a web page in a local browser could otherwise join), and a
per-run token every client must give. The starting process makes the token and hands it
to its children in HIL_BUS_TOKEN; a server started without one makes its own and leaves it
in a file only this user can read (token_path), where clients of the same user find it.
Each refusal is one line in the server's log (--log FILE, else stderr), without the token.

    python -m dbc.loopback --port 54701 [--idle-exit-s 5] [--log FILE]
"""

import argparse
import hmac
import logging
import os
import re
import secrets
import signal
import socket
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlparse

DEFAULT_PORT = 54701
HOST = "127.0.0.1"      # never anything but loopback (docs/can-contract.md §5)
TOKEN_ENV = "HIL_BUS_TOKEN"   # the per-run token, from the starting process to its children
TOKEN_PATH = "bus/"           # a client names the server as ws://127.0.0.1:PORT/bus/TOKEN
SHUTDOWN_POLL_S = 0.05        # serve_forever's poll: a stop waits up to this long (a campaign stops one per run)


def new_token() -> str:
    return secrets.token_urlsafe(24)


def token_path(port: int) -> Path:
    """Where a server that made its own token leaves it (this user's runtime dir, mode 0600)."""
    base = os.environ.get("XDG_RUNTIME_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "hil-nmpc")
    return Path(base) / f"loopback-{port}.token"


def client_token(port: int) -> str | None:
    """The token a client of this process gives: HIL_BUS_TOKEN, else the server's token file, else none."""
    token = os.environ.get(TOKEN_ENV)
    if token:
        return token
    try:
        return token_path(port).read_text().strip() or None
    except OSError:
        return None


def client_url(port: int, token: str | None = None) -> str:
    """The WebSocket URL a client opens (the one place clients name the server)."""
    token = token if token is not None else client_token(port)
    return f"ws://{HOST}:{port}/" + (f"{TOKEN_PATH}{token}" if token else "")   # python-can-remote sends the path only


def redact(text: str) -> str:
    """`text` with any bus token replaced, for anything that may be printed or logged."""
    return re.sub(rf"/{TOKEN_PATH}[^\s/]+", f"/{TOKEN_PATH}<token>", text)


@contextmanager
def run_token():
    """A per-run token in HIL_BUS_TOKEN for this process and the children it starts (kept if one is set)."""
    if os.environ.get(TOKEN_ENV):
        yield os.environ[TOKEN_ENV]
        return
    os.environ[TOKEN_ENV] = token = new_token()
    try:
        yield token
    finally:
        os.environ.pop(TOKEN_ENV, None)


def _server_class():
    from can_remote.server import ClientRequestHandler, RemoteServer

    class GuardedHandler(ClientRequestHandler):
        def do_GET(self):
            server = self.server
            if self.headers.get("Upgrade", "").lower() != "websocket":
                return server.refuse(self, 404, f"GET {urlparse(self.path).path} is not a bus connection (this server has no web UI)")
            origin = self.headers.get("Origin")
            if origin is not None:
                return server.refuse(self, 403, f"WebSocket upgrade with a browser Origin {origin[:80]!r}")
            path = urlparse(self.path).path.lstrip("/")
            given = path[len(TOKEN_PATH):] if path.startswith(TOKEN_PATH) else ""
            if not given or not hmac.compare_digest(given.encode(), server.token.encode()):
                return server.refuse(self, 403, "wrong token" if given else "missing token")
            self.start_websocket()

        def start_websocket(self):
            from dbc.relay import serve_client
            serve_client(self, self.server.relay)     # frames relayed as they are (dbc.relay), not via a virtual bus each

        def do_POST(self):
            self.server.refuse(self, 405, "POST is not a bus connection")

    class GuardedServer(RemoteServer):
        """python-can-remote's server behind the checks above (its handler class is fixed in its
        constructor, so the guarded one is put in after)."""

        def __init__(self, host, port, token: str, log=None, channel: str = "hil", **config):
            from dbc.relay import RelayBus
            super().__init__(host, port, channel=channel, **config)
            self.RequestHandlerClass = GuardedHandler
            self.relay = RelayBus(channel)
            self.token = token
            self.log = log or sys.stderr
            self.refused = 0
            self._log_lock = threading.Lock()

        def refuse(self, handler, code: int, reason: str) -> None:
            with self._log_lock:
                self.refused += 1
                print(f"loopback bus: refused a client from {handler.client_address[0]}:{handler.client_address[1]}: {reason}",
                      file=self.log, flush=True)
            handler.send_error(code)

    return GuardedServer


def is_listening(port: int, timeout_s: float = 0.2) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        return sock.connect_ex((HOST, port)) == 0


def _terminate(signum, frame):
    raise KeyboardInterrupt


def serve(port: int = DEFAULT_PORT, idle_exit_s: float | None = 5.0, channel: str = "hil", token: str | None = None,
          log_path: str | None = None) -> int:
    from dbc.realtime import RT_PRIORITY_BUS, lock_memory, set_fifo
    sched = f"{set_fifo(RT_PRIORITY_BUS)}, {lock_memory()}"
    logging.getLogger("can_remote").setLevel(logging.WARNING)
    logging.getLogger("can").setLevel(logging.WARNING)
    own_token = token is None
    token = token or new_token()
    log = open(log_path, "a") if log_path else None
    try:
        server = _server_class()(HOST, port, token, log=log, interface="virtual", channel=channel, receive_own_messages=False)
    except OSError as exc:
        print(f"loopback bus: cannot listen on {HOST}:{port}: {exc.strerror}; another server may own the port", flush=True)
        return 1
    if own_token:        # nobody handed us one: leave it where this user's clients look (not other users)
        path = token_path(port)
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token)
    signal.signal(signal.SIGTERM, _terminate)     # a normal stop: the token file goes with the server
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": SHUTDOWN_POLL_S}, daemon=True)
    thread.start()
    print(f"loopback bus ready on ws://{HOST}:{port}/ ({sched})", flush=True)
    idle_since = time.monotonic()
    seen_client = False
    try:
        while True:
            time.sleep(0.2)
            if server.relay.clients:
                seen_client = True
                idle_since = time.monotonic()
            elif idle_exit_s is not None and time.monotonic() - idle_since > (idle_exit_s if seen_client else max(idle_exit_s, 30.0)):
                break
    except KeyboardInterrupt:
        pass
    server.shutdown()
    server.server_close()
    if own_token:
        token_path(port).unlink(missing_ok=True)
    if log is not None:
        log.close()
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dbc.loopback", description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=DEFAULT_PORT)
    parser.add_argument("--idle-exit-s", type=float, default=5.0,
                        help="stop this many seconds after the last client left (negative: never)")
    parser.add_argument("--log", default=None, metavar="FILE", help="append refused connections here (default stderr)")
    args = parser.parse_args(argv)
    return serve(args.port, None if args.idle_exit_s < 0 else args.idle_exit_s, token=os.environ.get(TOKEN_ENV) or None,
                 log_path=args.log)


if __name__ == "__main__":
    raise SystemExit(main())
