"""One way for every process to open its bus, from one short spec (the specs, the SocketCAN
probe and the loopback server are dbc.busenv).

A bus that fails under a running process (a receive that raises, the server gone) is
handled by ResilientBus: it says so once on stderr, reconnects with backoff where the spec
can be reopened, and gives up after BUS_GIVE_UP_S, which the process turns into FAULT (ECU)
or the safe state (plant), a summary and a non-zero exit.
"""

import socket
import sys
import threading
import time

import can

from dbc import loopback
from dbc.busenv import BusSpecError, ensure_loopback_server, parse_spec, resolve, socketcan_status

__all__ = ["BITRATE", "BUS_GIVE_UP_S", "BusSpecError", "ResilientBus", "open_bus", "resolve", "socketcan_status"]

BITRATE = 500_000
HANDSHAKE_TIMEOUT_S = 1.5        # a port held by something that is not a loopback server: error within 2 s
BUS_GIVE_UP_S = 3.0              # a failed bus is reopened with backoff for this long, then the process gives up
RECONNECT_BACKOFF_S = (0.05, 0.1, 0.2, 0.5, 1.0)   # waits between reopen attempts (the last one repeats)


def open_bus(spec: str = "auto") -> can.BusABC:
    """Open the bus a spec names. Raises BusSpecError with a one-line reason."""
    bus_spec = parse_spec(resolve(spec))
    if bus_spec.kind == "socketcan":
        ok, reason = socketcan_status(bus_spec.config["channel"])
        if not ok:
            raise BusSpecError(reason)
    config = dict(bus_spec.config)
    if bus_spec.port is not None:
        ensure_loopback_server(bus_spec.port)
        config["channel"] = loopback.client_url(bus_spec.port)    # the token of a server started just now
    return _connect(bus_spec.text, config)


def _connect(spec: str, config: dict) -> can.BusABC:
    """can.Bus(**config): the one call that opens a client of any bus, the loopback server's
    included; a remote (loopback) handshake that does not complete within HANDSHAKE_TIMEOUT_S
    means the port is held by something else."""
    remote = config["interface"] == "remote"
    previous = socket.getdefaulttimeout()
    if remote:
        socket.setdefaulttimeout(HANDSHAKE_TIMEOUT_S)
    try:
        if remote:             # python-can-remote's client, its reads buffered and its cycles' frames in one write
            from dbc.wsframes import LoopbackClientBus
            bus = LoopbackClientBus(**{k: v for k, v in config.items() if k != "interface"})
        else:
            bus = can.Bus(**config)
    except Exception as exc:  # python-can backends raise assorted errors
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if remote:
            port = spec.partition(":")[2] or loopback.DEFAULT_PORT
            if "response status" in text:     # a loopback server that said no: 403 for a wrong or missing token
                raise BusSpecError(f"cannot open bus {spec!r}: the loopback bus server on 127.0.0.1:{port} refused this client "
                                   f"(wrong or missing token); run it from the process that started the bus, which sets "
                                   f"{loopback.TOKEN_ENV}") from None
            raise BusSpecError(f"cannot open bus {spec!r}: 127.0.0.1 port {port} "
                               f"does not answer as a loopback bus server ({text}); something else holds it? "
                               f"use --bus loopback:<other port>") from None
        raise BusSpecError(f"cannot open bus {spec!r}: {text}") from None
    finally:
        if remote:
            socket.setdefaulttimeout(previous)
    if remote:
        bus.socket.settimeout(None)
        bus.channel_info = loopback.redact(str(bus.channel_info))    # the token stays out of every log
        bus.channel = loopback.redact(str(bus.channel))
    return bus


def _cause(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class ResilientBus(can.BusABC):
    """A bus that survives its own failure: recv/send never raise; on a failure the cause is
    printed once (one line, stderr), the bus is reopened with backoff (RECONNECT_BACKOFF_S) and,
    when that has not worked for `give_up_s`, `gave_up` is set. `down` tells the process to go
    to FAULT or the safe state while the bus is away."""

    def __init__(self, spec: str, who: str = "bus", give_up_s: float = BUS_GIVE_UP_S, reconnect: bool = True,
                 log=sys.stderr):
        self.spec = resolve(spec)
        self.who = who
        self.give_up_s = give_up_s
        self.reconnect = reconnect
        self.log = log
        bus_spec = parse_spec(self.spec)
        self._config, self._port = dict(bus_spec.config), bus_spec.port
        self._inner = open_bus(self.spec)
        self._lock = threading.Lock()
        self.failures = []            # (monotonic time, cause) of every failure
        self.reconnects = 0
        self.down_since = None
        self.gave_up = False
        self._next_try = 0.0
        self._tries = 0
        self.channel_info = getattr(self._inner, "channel_info", self.spec)
        super().__init__(channel=self.spec)

    @property
    def down(self) -> bool:
        return self.down_since is not None

    @property
    def cause(self) -> str | None:
        return self.failures[-1][1] if self.failures else None

    def _fail(self, exc: BaseException) -> None:
        with self._lock:
            if self.down_since is not None:
                return
            now = time.monotonic()
            self.down_since = now
            self.failures.append((now, _cause(exc)))
            self._next_try, self._tries = now + RECONNECT_BACKOFF_S[0], 0
            inner, self._inner = self._inner, None
        what = f"reconnecting for up to {self.give_up_s:.1f} s" if self.reconnect else "no reconnect"
        print(f"{self.who}: bus {self.spec} failed ({_cause(exc)}); {what}", file=self.log, flush=True)
        _close(inner)

    def _try_reopen(self) -> None:
        now = time.monotonic()
        if self.gave_up:
            return
        if not self.reconnect or now - self.down_since > self.give_up_s:
            self.gave_up = True
            print(f"{self.who}: bus {self.spec} still down after {now - self.down_since:.1f} s ({self.cause}); giving up",
                  file=self.log, flush=True)
            return
        if now < self._next_try:
            return
        self._tries += 1
        self._next_try = now + RECONNECT_BACKOFF_S[min(self._tries, len(RECONNECT_BACKOFF_S) - 1)]
        config = dict(self._config)
        if self._port is not None:
            config["channel"] = loopback.client_url(self._port)
        try:
            inner = _connect(self.spec, config)
        except BusSpecError:
            return
        with self._lock:
            self._inner, self.down_since = inner, None
            self.reconnects += 1
        print(f"{self.who}: bus {self.spec} back after {time.monotonic() - self.failures[-1][0]:.2f} s", file=self.log, flush=True)

    def _recv_internal(self, timeout):
        inner = self._inner
        if inner is None:
            self._try_reopen()
            time.sleep(min(timeout or 0.05, 0.05))
            return None, False
        try:
            return inner.recv(timeout), False
        except Exception as exc:    # WebsocketClosed, OSError, can.CanError ...: the bus is gone
            self._fail(exc)
            return None, False

    def send(self, msg, timeout=None):
        inner = self._inner
        if inner is None:
            raise can.CanOperationError(f"bus {self.spec} is down ({self.cause})")
        try:
            inner.send(msg, timeout)
        except Exception as exc:
            self._fail(exc)
            raise can.CanOperationError(f"bus {self.spec} failed ({_cause(exc)})") from None

    def send_burst(self, msgs) -> None:
        """Frames in order, in one write where the bus offers it (dbc.wsframes: the loopback bus)."""
        inner = self._inner
        if inner is None:
            raise can.CanOperationError(f"bus {self.spec} is down ({self.cause})")
        try:
            send_frames(inner, msgs, strict=True)
        except Exception as exc:
            self._fail(exc)
            raise can.CanOperationError(f"bus {self.spec} failed ({_cause(exc)})") from None

    def status(self) -> dict:
        return {"spec": self.spec, "failures": [{"t_monotonic": round(t, 4), "cause": c} for t, c in self.failures],
                "reconnects": self.reconnects, "down": self.down, "gave_up": self.gave_up}

    def shutdown(self):
        inner, self._inner = self._inner, None
        if inner is not None:
            _close(inner)
        super().shutdown()


def send_frames(bus, frames, strict: bool = False) -> int:
    """Send `frames` in order: as one burst where the bus offers it (the loopback bus: one write, so
    the frames of a cycle wake each receiver once), else one by one. Returns how many were not sent
    (strict: raises the first error instead)."""
    frames = list(frames)
    burst = getattr(bus, "send_burst", None)
    if burst is not None and len(frames) > 1:
        try:
            burst(frames)
            return 0
        except Exception:
            if strict:
                raise
            return len(frames)
    failed = 0
    for frame in frames:
        try:
            bus.send(frame)
        except Exception:
            if strict:
                raise
            failed += 1
    return failed


def _close(bus) -> None:
    """Shut a bus down that may be dead: its close handshake may fail, and then nothing is left to close
    (marked shut, so python-can does not try again, with a traceback, when it is collected)."""
    try:
        bus.shutdown()
    except Exception:
        bus._is_shutdown = True
