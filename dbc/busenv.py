"""The bus environment of this machine, in one place: what a bus spec means (BusSpec), whether
SocketCAN is usable (the one probe), which bus 'auto' is, the loopback bus server (the one
launcher) and a free port on 127.0.0.1.

    socketcan:vcan0          any SocketCAN channel (python-can 'socketcan')
    loopback[:PORT]          cross-process virtual bus on 127.0.0.1 (dbc.loopback), started when needed
    auto                     vcan0 when usable, loopback otherwise (says which on stderr)
    virtual[:CHANNEL]        in-process python-can virtual bus (unit tests only)
    interface=pcan,channel=PCAN_USBBUS1,bitrate=500000
                             any python-can configuration as key=value pairs (values typed by
                             python-can's own can.util.cast_from_string, as in its config files)

Opening a bus (and surviving its failure) is dbc.bus; `hil vcan up` is tools/vcan.py.
"""

import errno
import os
import select
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from dbc import loopback

ARPHRD_CAN = 280                 # /sys/class/net/<if>/type of a CAN interface
IFF_UP = 0x1
SERVER_START_TIMEOUT_S = 10.0    # a loopback server says it is ready within this long, or the port is taken
NO_CAN_HINT = "use --bus loopback, or the vcan0 test in a VM (tools/vm.py)"
SPEC_HELP = "use socketcan:vcan0, loopback, auto or interface=...,channel=..."


class BusSpecError(ValueError):
    """The bus spec cannot be opened; the message says why and what to do."""


@dataclass(frozen=True)
class BusSpec:
    """A parsed bus spec: python-can's keyword arguments, and the loopback server's port."""
    text: str                                   # the spec as given ('auto' resolved)
    kind: str                                   # socketcan | loopback | virtual | config
    config: dict = field(default_factory=dict)  # can.Bus(**config)
    port: int | None = None                     # loopback: the server's TCP port on 127.0.0.1


def parse_spec(spec: str) -> BusSpec:
    """The BusSpec of a spec string (nothing is started or opened)."""
    import can.util
    spec = spec.strip()
    if not spec:
        raise BusSpecError(f"empty bus spec; {SPEC_HELP}")
    kind, _, arg = spec.partition(":")
    if kind == "socketcan":
        return BusSpec(spec, "socketcan", {"interface": "socketcan", "channel": arg or "vcan0"})
    if kind == "loopback":
        try:
            port = int(arg) if arg else loopback.DEFAULT_PORT
        except ValueError:
            raise BusSpecError(f"bad loopback port {arg!r} in bus spec {spec!r}; use loopback or loopback:54701") from None
        if not 1 <= port <= 65535:
            raise BusSpecError(f"loopback port {port} in bus spec {spec!r} is outside 1-65535; use e.g. loopback:54701")
        return BusSpec(spec, "loopback", {"interface": "remote", "channel": loopback.client_url(port)}, port)
    if kind == "virtual":
        return BusSpec(spec, "virtual", {"interface": "virtual", "channel": arg or "hil", "receive_own_messages": False})
    if "=" in spec:
        config = {}
        for item in spec.split(","):
            key, eq, value = item.partition("=")
            if not eq or not key.strip():
                raise BusSpecError(f"bad item {item!r} in bus spec {spec!r}; expected key=value pairs")
            config[key.strip()] = can.util.cast_from_string(value.strip())
        if "interface" not in config:
            raise BusSpecError(f"bus spec {spec!r} needs interface=...; e.g. interface=pcan,channel=PCAN_USBBUS1")
        return BusSpec(spec, "config", config)
    raise BusSpecError(f"unknown bus spec {spec!r}; {SPEC_HELP}")


# --- SocketCAN --------------------------------------------------------------------------------
def af_can_problem() -> str | None:
    """None if an AF_CAN raw socket can be created here, else a one-line reason."""
    if not sys.platform.startswith("linux"):
        return f"SocketCAN needs Linux (this is {sys.platform}); {NO_CAN_HINT}"
    if not hasattr(socket, "AF_CAN") or not hasattr(socket, "CAN_RAW"):
        return f"this Python has no SocketCAN (socket.AF_CAN missing); {NO_CAN_HINT}"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"this kernel ({os.uname().release}) has no SocketCAN ({os.strerror(exc.errno)}); {NO_CAN_HINT}"
    return None


def interface_state(channel: str) -> str | None:
    """None if the interface exists, is CAN and is up (or sysfs cannot tell); else what is wrong."""
    path = Path("/sys/class/net") / channel
    if not path.exists():
        return f"no interface {channel}"
    try:
        kind = int((path / "type").read_text().strip())
        flags = int((path / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return None
    if kind != ARPHRD_CAN:
        return f"interface {channel} exists but is not a CAN interface (type {kind})"
    if not flags & IFF_UP:
        return f"interface {channel} is down"
    return None


def socketcan_status(channel: str = "vcan0") -> tuple[bool, str]:
    """(usable, reason): can this process open `channel` with SocketCAN right now? The one probe
    (`hil vcan status` adds python-can's own open to it)."""
    problem = af_can_problem()
    if problem:
        return False, problem
    state = interface_state(channel)
    if state:
        hint = "choose another channel" if "not a CAN" in state else "run `hil vcan up` (as root) or use --bus loopback"
        return False, f"SocketCAN: {state}; {hint}"
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
        try:
            sock.bind((channel,))
        except OSError as exc:
            reason = "does not exist" if exc.errno in (errno.ENODEV, errno.ENXIO) else os.strerror(exc.errno)
            return False, f"SocketCAN channel {channel} {reason}; run `hil vcan up` (as root) or use --bus loopback"
    return True, f"SocketCAN {channel} is up"


def resolve(spec: str, bring_up=None, prefix: str = "") -> str:
    """Turn 'auto' into a concrete spec and say which on stderr (other specs pass through): vcan0
    when usable, else (with `bring_up`, e.g. tools.vcan.vcan_up) vcan0 once brought up, else loopback."""
    if spec != "auto":
        return spec
    ok, reason = socketcan_status("vcan0")
    if not ok and bring_up is not None:
        ok, reason = bring_up("vcan0")
    chosen = "socketcan:vcan0" if ok else "loopback"
    print(f"{prefix}bus auto -> {chosen} ({reason})", file=sys.stderr, flush=True)
    return chosen


# --- the loopback bus server --------------------------------------------------------------------
def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for a private loopback bus)."""
    with socket.socket() as s:
        s.bind((loopback.HOST, 0))
        return s.getsockname()[1]


def start_loopback_server(port: int, idle_exit_s: float | None = None, detached: bool = False,
                          timeout_s: float = SERVER_START_TIMEOUT_S, log_path=None, popen=subprocess.Popen) -> subprocess.Popen:
    """The one launcher of a loopback bus server (`python -m dbc.loopback`) on 127.0.0.1:port.
    Returns once it listens. idle_exit_s None: it runs until stopped (the caller terminates it);
    detached: its own session and no pipe to this process, so it outlives it (it then stops by
    itself idle_exit_s after its last client); log_path: where it logs refused clients; popen: what
    starts it (subprocess.Popen's interface: a campaign worker's zygote). BusSpecError if it does not come up."""
    args = [sys.executable, "-m", "dbc.loopback", "--port", str(port),
            "--idle-exit-s", str(-1 if idle_exit_s is None else idle_exit_s),
            *(("--log", str(log_path)) if log_path else ())]
    problem = f"loopback bus server did not come up on {loopback.HOST}:{port} within {timeout_s:.0f} s"
    deadline = time.monotonic() + timeout_s
    if detached:
        proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        while not loopback.is_listening(port):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise BusSpecError(f"{problem}; is the port taken? try --bus loopback:<other port>")
            time.sleep(0.05)
        return proc
    proc = popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline() if ready else ""
    if not line.startswith("loopback bus ready"):      # not `"ready" in line`: "Address already in use"
        proc.kill()
        proc.wait(5)
        raise BusSpecError(f"{problem}: {line.strip() or 'no ready line'}; try --bus loopback:<other port>")
    return proc


def stop_server(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """Terminate a server start_loopback_server started (killed if it does not stop in time)."""
    proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout_s)
    if proc.stdout is not None:
        proc.stdout.close()


def ensure_loopback_server(port: int = loopback.DEFAULT_PORT) -> bool:
    """Start a detached loopback bus server on 127.0.0.1:port unless one is listening; True if
    started here. It stops by itself a few seconds after its last client leaves."""
    if loopback.is_listening(port):
        return False
    start_loopback_server(port, idle_exit_s=5.0, detached=True)
    return True
