"""One way for every process to open its bus, from one short spec.

    socketcan:vcan0          any SocketCAN channel (python-can 'socketcan')
    loopback[:PORT]          cross-process virtual bus on 127.0.0.1 (dbc.loopback), started when needed
    auto                     vcan0 when usable, loopback otherwise (says which on stderr)
    virtual[:CHANNEL]        in-process python-can virtual bus (unit tests only)
    interface=pcan,channel=PCAN_USBBUS1,bitrate=500000
                             any python-can configuration as key=value pairs
"""

import errno
import os
import socket
import subprocess
import sys
import time

import can

from dbc import loopback

BITRATE = 500_000


class BusSpecError(ValueError):
    """The bus spec cannot be opened; the message says why and what to do."""


def socketcan_status(channel: str = "vcan0") -> tuple[bool, str]:
    """(usable, reason): can this process open `channel` with SocketCAN right now?"""
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python/OS has no SocketCAN (socket.AF_CAN missing); use --bus loopback"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"this kernel has no SocketCAN ({os.strerror(exc.errno)}); use --bus loopback, or the VM test (tools/vm.py)"
    try:
        sock.bind((channel,))
    except OSError as exc:
        reason = "does not exist" if exc.errno in (errno.ENODEV, errno.ENXIO) else os.strerror(exc.errno)
        return False, f"SocketCAN channel {channel} {reason}; run `hil vcan up` (as root) or use --bus loopback"
    finally:
        sock.close()
    try:
        with open(f"/sys/class/net/{channel}/operstate") as f:
            state = f.read().strip()
        if state not in ("up", "unknown"):
            return False, f"SocketCAN channel {channel} is {state}; run `hil vcan up`"
    except OSError:
        pass
    return True, f"SocketCAN {channel} is up"


def ensure_loopback_server(port: int = loopback.DEFAULT_PORT, timeout_s: float = 10.0) -> bool:
    """Start a loopback bus server on 127.0.0.1:port unless one is listening. True if started here.
    It runs detached and stops by itself a few seconds after its last client leaves."""
    if loopback.is_listening(port):
        return False
    subprocess.Popen([sys.executable, "-m", "dbc.loopback", "--port", str(port)],
                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                     start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if loopback.is_listening(port):
            return True
        time.sleep(0.05)
    raise BusSpecError(f"loopback bus server did not come up on 127.0.0.1:{port} within {timeout_s:.0f} s; "
                       f"is the port taken? try --bus loopback:<other port>")


def resolve(spec: str) -> str:
    """Turn 'auto' into a concrete spec (and say which on stderr); other specs pass through."""
    if spec != "auto":
        return spec
    ok, reason = socketcan_status("vcan0")
    chosen = "socketcan:vcan0" if ok else "loopback"
    print(f"bus auto -> {chosen} ({reason})", file=sys.stderr)
    return chosen


def parse(spec: str) -> dict:
    """python-can keyword arguments for a spec (without starting anything)."""
    spec = spec.strip()
    if not spec:
        raise BusSpecError("empty bus spec; use socketcan:vcan0, loopback, auto or interface=...,channel=...")
    kind, _, arg = spec.partition(":")
    if kind == "socketcan":
        return {"interface": "socketcan", "channel": arg or "vcan0"}
    if kind == "loopback":
        try:
            port = int(arg) if arg else loopback.DEFAULT_PORT
        except ValueError:
            raise BusSpecError(f"bad loopback port {arg!r} in bus spec {spec!r}; use loopback or loopback:54701") from None
        return {"interface": "remote", "channel": f"ws://{loopback.HOST}:{port}/", "_port": port}
    if kind == "virtual":
        return {"interface": "virtual", "channel": arg or "hil", "receive_own_messages": False}
    if "=" in spec:
        config = {}
        for item in spec.split(","):
            key, eq, value = item.partition("=")
            if not eq:
                raise BusSpecError(f"bad item {item!r} in bus spec {spec!r}; expected key=value pairs")
            config[key.strip()] = int(value) if value.strip().isdigit() else value.strip()
        if "interface" not in config:
            raise BusSpecError(f"bus spec {spec!r} needs interface=...; e.g. interface=pcan,channel=PCAN_USBBUS1")
        return config
    raise BusSpecError(f"unknown bus spec {spec!r}; use socketcan:vcan0, loopback, auto or interface=...,channel=...")


def open_bus(spec: str = "auto") -> can.BusABC:
    """Open the bus a spec names. Raises BusSpecError with a one-line reason."""
    spec = resolve(spec)
    config = parse(spec)
    port = config.pop("_port", None)
    if config["interface"] == "socketcan":
        ok, reason = socketcan_status(config["channel"])
        if not ok:
            raise BusSpecError(reason)
    if port is not None:
        ensure_loopback_server(port)
    try:
        return can.Bus(**config)
    except Exception as exc:  # python-can backends raise assorted errors
        raise BusSpecError(f"cannot open bus {spec!r}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
