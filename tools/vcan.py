"""SocketCAN ``vcan`` helpers: is a channel usable natively, and bring one up.

Backs ``hil vcan status`` and ``hil vcan up`` (see :func:`main_status` and
:func:`main_up`), and is used by the vcan test to decide between running
natively and booting a VM (``tools/vm.py``).


Everything here is local to this machine: SocketCAN sockets and ``ip link``
only, no network traffic.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

from dbc.busenv import NO_CAN_HINT, af_can_problem, interface_state, socketcan_status

__all__ = ["vcan_status", "vcan_up", "main_status", "main_up"]

def _kernel_has_can_modules(module: str = "can") -> bool | None:
    """True/False if /lib/modules/<running kernel> tells; None if it can't be seen."""
    moddir = Path("/lib/modules") / platform.release()
    if not moddir.is_dir():
        return None
    builtin = moddir / "modules.builtin"
    try:
        if builtin.is_file() and f"/{module}.ko" in builtin.read_text():
            return True
    except OSError:
        pass
    sub = {"can": "net/can", "vcan": "drivers/net/can"}.get(module, "")
    return any((moddir / "kernel" / sub).glob(f"{module}.ko*"))


def _up_cmd(channel: str) -> str:
    return "hil vcan up" + ("" if channel == "vcan0" else f" --channel {channel}")


def vcan_status(channel: str = "vcan0") -> tuple[bool, str]:
    """Can python-can's ``socketcan`` interface open ``channel`` here, natively? The bus
    layer's probe (dbc.busenv.socketcan_status), then python-can's own open.

    Returns ``(usable, reason)``; ``reason`` is a one-line, user-facing message
    (what is wrong and what to do, or what was found when usable).
    """
    ok, reason = socketcan_status(channel)
    if not ok:
        return False, reason.replace("`hil vcan up`", f"`{_up_cmd(channel)}`")
    try:
        import can  # imported late: slow, and not needed to say "no AF_CAN"

        bus = can.Bus(interface="socketcan", channel=channel)
    except Exception as e:  # noqa: BLE001 - any failure is "not usable", with its text
        return False, f"python-can cannot open socketcan:{channel} ({type(e).__name__}: {e})"
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001
        pass
    return True, f"socketcan:{channel} is up and can be opened"


def _run(cmd: list[str]) -> tuple[int, str]:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    except FileNotFoundError:
        return 127, f"{cmd[0]}: command not found"
    except subprocess.TimeoutExpired:
        return 124, f"{' '.join(cmd)}: timed out"
    return r.returncode, (r.stderr.strip() or r.stdout.strip())


def _is_root() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0


def vcan_up(channel: str = "vcan0") -> tuple[bool, str]:
    """Bring up a virtual CAN interface: ``modprobe vcan; ip link add dev <ch>
    type vcan; ip link set up <ch>``.

    Idempotent: an interface that is already up is fine. Returns ``(ok,
    message)`` with a one-line message saying what was done, or why it cannot
    be done here and what to do instead.
    """
    ok, why = vcan_status(channel)
    if ok:
        return True, f"{channel} is already up"
    problem = af_can_problem()
    if problem:
        # Creating the socket auto-loads can.ko where the kernel has it; if
        # that failed, try explicitly (gives a better error) before giving up.
        if _is_root() and shutil.which("modprobe") and _kernel_has_can_modules("can"):
            _run(["modprobe", "can"])
            _run(["modprobe", "can_raw"])
            problem = af_can_problem()
        if problem:
            return False, problem
    state = interface_state(channel)
    if state and "not a CAN interface" in state:
        return False, f"{state}: choose another --channel"
    if not _is_root():
        return False, (
            f"{state or why}, and setting it up needs root: run `sudo {_up_cmd(channel)}` "
            f"(or: sudo modprobe vcan && sudo ip link add dev {channel} type vcan && "
            f"sudo ip link set up {channel})"
        )
    if shutil.which("ip") is None:
        return False, "`ip` not found: install iproute2 (apt-get install iproute2)"

    done: list[str] = []
    if not (Path("/sys/class/net") / channel).exists():
        if not Path("/sys/module/vcan").exists():
            rc, out = _run(["modprobe", "vcan"])
            if rc != 0 and not Path("/sys/module/vcan").exists():
                has = _kernel_has_can_modules("vcan")
                hint = (
                    f"this kernel ({platform.release()}) has no vcan module"
                    if has is False or has is None
                    else "modprobe vcan failed"
                )
                return False, (
                    f"{hint} ({out or f'modprobe exit {rc}'}); on Ubuntu install "
                    f"linux-modules-extra-{platform.release()}; else {NO_CAN_HINT}"
                )
            done.append("modprobe vcan")
        rc, out = _run(["ip", "link", "add", "dev", channel, "type", "vcan"])
        if rc != 0 and not (Path("/sys/class/net") / channel).exists():
            return False, f"ip link add dev {channel} type vcan failed: {out}"
        done.append(f"ip link add dev {channel} type vcan")
    rc, out = _run(["ip", "link", "set", "up", channel])
    if rc != 0:
        return False, f"ip link set up {channel} failed: {out}"
    done.append(f"ip link set up {channel}")
    ok, why = vcan_status(channel)
    if not ok:
        return False, f"{channel} was set up ({'; '.join(done)}) but is still not usable: {why}"
    return True, f"{channel} is up ({'; '.join(done)})"


# --- CLI glue (wired into `hil vcan ...` by tools/cli.py) --------------------


def main_status(args: argparse.Namespace) -> int:
    """``hil vcan status [--channel CH] [--json]``: exit 0 if usable, 1 if not."""
    channel = getattr(args, "channel", None) or "vcan0"
    ok, msg = vcan_status(channel)
    if getattr(args, "json", False):
        print(json.dumps({"channel": channel, "usable": ok, "reason": msg}))
    else:
        print(f"{channel}: {'usable' if ok else 'not usable'}: {msg}")
    return 0 if ok else 1


def main_up(args: argparse.Namespace) -> int:
    """``hil vcan up [--channel CH] [--json]``: exit 0 if up, 1 if it can't be."""
    channel = getattr(args, "channel", None) or "vcan0"
    ok, msg = vcan_up(channel)
    if getattr(args, "json", False):
        print(json.dumps({"channel": channel, "ok": ok, "message": msg}))
    else:
        print(msg, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1
