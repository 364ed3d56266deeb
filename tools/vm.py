"""Run a command in a throw-away Linux VM that has SocketCAN ``vcan0``.

For machines whose own kernel has no CAN (this project's CI): boot a Debian
kernel that ships ``vcan`` as a module under QEMU with virtme-ng (``vng``),
sharing the host's root filesystem read-only over 9p, bring ``vcan0`` up in the
guest and run a shell command there as root.

Needs (``tools/install_system_deps.sh`` installs the Debian part):
  Debian: qemu-system-x86, linux-image-amd64, busybox-static (vng builds an
  initramfs with it, since the Debian kernel has 9p/virtio as modules), kmod,
  iproute2, can-utils (for candump); PyPI: virtme-ng (in the ``test`` extra).

The guest:
  * sees the host filesystem at the same paths, read-only (so the same python,
    site-packages and repository); writes go only to the directories passed as
    ``rwdirs`` (plus a private control directory). ``/tmp`` in the guest is an
    overlay: files written there outside an rwdir vanish with the VM.
  * runs with this environment (see :func:`guest_env`): ``PATH`` with the bin
    directory of the host's ``sys.executable`` first (so ``python3``, ``hil``,
    ``pytest`` are the host's), ``PYTHONPATH`` = the repository root,
    ``PYTHONDONTWRITEBYTECODE=1`` (the tree is read-only), ``HOME=/root``,
    ``HIL_IN_VM=1``, ``HIL_PYTHON`` = the host's ``sys.executable``.
  * has no network (vng's default); timing is TCG emulation, several times
    slower than native: test function, not deadlines. Python takes ~9 s to
    import python-can + cantools there.

Measured here (2 vCPUs, TCG, 2-core host): 20-22 s for a boot that runs ``true``;
tests/test_vcan_vm.py's whole run 52 s on a quiet host, 95-125 s while the
host's 2 cores were busy with other work (Python start-up in the guest is the
cost that varies: 5-9 s for ``python3 -c pass``, 9-27 s for ``import can``).

``python -m tools.vm [--timeout S] -- COMMAND...`` runs a command from a shell.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

__all__ = [
    "REPO_ROOT",
    "find_kernel",
    "find_vng",
    "vm_available",
    "guest_env",
    "run_in_vm",
]

REPO_ROOT = Path(__file__).resolve().parents[1]

#: exit status returned when the VM run hit its timeout (like coreutils `timeout`)
TIMEOUT_RC = 124
#: exit status returned when the guest never reported the command's status
NO_STATUS_RC = 125

INSTALL_HINT = "run `sudo tools/install_system_deps.sh` and `pip install -e '.[test]'`"


def _version_key(name: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def find_kernel(boot: Path = Path("/boot"), modules: Path = Path("/lib/modules")) -> Path | None:
    """Newest ``/boot/vmlinuz-<ver>`` whose ``/lib/modules/<ver>`` has ``vcan.ko*``."""
    try:
        images = sorted(boot.glob("vmlinuz-*"), key=lambda p: _version_key(p.name), reverse=True)
    except OSError:
        return None
    for img in images:
        ver = img.name[len("vmlinuz-"):]
        can_dir = modules / ver / "kernel" / "drivers" / "net" / "can"
        if any(can_dir.glob("vcan.ko*")) and os.access(img, os.R_OK):
            return img
    return None


def find_vng() -> str | None:
    """``vng`` next to this Python (the project's venv, activated or not), else on PATH.

    The venv's own copy comes first so that a fresh machine finds the same one as a
    developer's, whatever else is on PATH."""
    cand = Path(sys.executable).parent / "vng"
    if cand.is_file() and os.access(cand, os.X_OK):
        return str(cand)
    return shutil.which("vng")


def vng_host_env(vng: str) -> dict[str, str]:
    """The environment ``vng`` runs in on the host: ours, with the directories of ``vng`` and of
    this Python first on PATH. vng starts ``virtme-run`` (and its helpers) by bare name, and on a
    fresh machine those exist only in the venv's bin directory."""
    env = dict(os.environ)
    first = [str(Path(vng).parent), str(Path(sys.executable).parent)]
    rest = [d for d in env.get("PATH", "").split(os.pathsep) if d]
    env["PATH"] = os.pathsep.join(dict.fromkeys(first + rest))
    return env


def _find_busybox() -> str | None:
    for name in ("busybox-static", "busybox.static", "busybox"):
        p = shutil.which(name, path=os.environ.get("PATH", "") + ":/bin:/usr/bin:/sbin:/usr/sbin")
        if p:
            return p
    return None


def vm_available() -> tuple[bool, str]:
    """Can :func:`run_in_vm` work here? ``(ok, one-line reason)``."""
    if not sys.platform.startswith("linux"):
        return False, f"the vcan0 VM needs a Linux host (this is {sys.platform})"
    if platform.machine() not in ("x86_64", "amd64"):
        return False, f"the vcan0 VM is set up for x86_64 hosts (this is {platform.machine()})"
    missing = []
    if find_vng() is None:
        missing.append("vng (pip: virtme-ng)")
    if shutil.which("qemu-system-x86_64") is None:
        missing.append("qemu-system-x86_64 (apt: qemu-system-x86)")
    if _find_busybox() is None:
        missing.append("busybox (apt: busybox-static)")
    for cmd, pkg in (("modprobe", "kmod"), ("ip", "iproute2")):
        if shutil.which(cmd, path="/sbin:/usr/sbin:/bin:/usr/bin") is None:
            missing.append(f"{cmd} (apt: {pkg})")
    if find_kernel() is None:
        missing.append("a /boot/vmlinuz-* with a vcan module (apt: linux-image-amd64)")
    if missing:
        return False, "no vcan0 VM: missing " + ", ".join(missing) + f"; {INSTALL_HINT}"
    return True, f"vcan0 VM available (kernel {find_kernel()}, vng {find_vng()})"


def guest_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment exported in the guest before the command runs."""
    pybin = str(Path(sys.executable).parent)
    env = {
        "PATH": f"{pybin}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "PYTHONPATH": str(REPO_ROOT),
        "PYTHONDONTWRITEBYTECODE": "1",
        "PYTHONUNBUFFERED": "1",
        "HOME": "/root",
        "LANG": "C.UTF-8",
        "HIL_IN_VM": "1",
        "HIL_PYTHON": sys.executable,
    }
    if extra:
        env.update(extra)
    return env


def _guest_wrapper(ctl: Path, cwd: Path, env: Mapping[str, str], channel: str) -> str:
    exports = "\n".join(f"export {k}={shlex.quote(v)}" for k, v in env.items())
    ch = shlex.quote(channel)
    st = shlex.quote(str(ctl / "exit_status"))
    return f"""#!/bin/sh
# generated by tools/vm.py: runs as root (init's child) in the guest
{exports}
cd {shlex.quote(str(cwd))} || {{ echo "vm: cannot cd to {cwd}" >&2; echo 126 > {st}; exit 126; }}
if ! {{ modprobe vcan && {{ [ -e /sys/class/net/{ch} ] || ip link add dev {ch} type vcan; }} && ip link set up {ch}; }}; then
    echo "vm: could not bring up {channel} in the guest" >&2
    echo {NO_STATUS_RC} > {st}
    exit {NO_STATUS_RC}
fi
/bin/sh {shlex.quote(str(ctl / "command.sh"))}
rc=$?
echo "$rc" > {st}
sync
exit "$rc"
"""


def _kill_group(proc: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGTERM, 5), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def run_in_vm(
    command: str,
    timeout_s: float = 300,
    cpus: int = 2,
    memory: str = "2G",
    cwd: str | os.PathLike | None = None,
    rwdirs: Iterable[str | os.PathLike] = (),
    env: Mapping[str, str] | None = None,
    channel: str = "vcan0",
    kernel: str | os.PathLike | None = None,
) -> subprocess.CompletedProcess:
    """Boot a VM, bring ``channel`` (vcan) up in it, run ``command`` (a
    ``/bin/sh`` script text) as root in ``cwd`` (default: current directory;
    shared with the host at the same path), and shut the VM down.

    ``rwdirs``: host directories the guest may write (e.g. where the command
    puts its results); everything else is read-only to the guest.
    ``env``: extra/overriding variables on top of :func:`guest_env`.

    Returns a ``CompletedProcess`` with the *guest command's* exit status
    (read from a status file the guest writes; vng also propagates it),
    stdout/stderr text of the guest command (and of vng/QEMU), and extra
    attributes ``duration_s`` (wall time of the whole VM run) and
    ``timed_out``. On timeout the VM is killed and ``returncode`` is 124; if the
    guest never reported a status (VM failed to boot, panic) it is vng's exit
    status, or 125 if that was 0. Raises ``RuntimeError`` if the VM tooling is
    missing (check :func:`vm_available` first).
    """
    ok, why = vm_available()
    if not ok:
        raise RuntimeError(why)
    vng = find_vng()
    kern = Path(kernel) if kernel else find_kernel()
    cwd_p = Path(cwd or os.getcwd()).resolve()
    ctl = Path(tempfile.mkdtemp(prefix="hil-vm-"))
    try:
        (ctl / "command.sh").write_text(command if command.endswith("\n") else command + "\n")
        (ctl / "guest.sh").write_text(_guest_wrapper(ctl, cwd_p, guest_env(env), channel))
        argv = [
            vng, "--disable-kvm", "--force-9p", "--run", str(kern), "--user", "root",
            "--cpus", str(cpus), "--memory", str(memory), "--cwd", str(cwd_p),
            f"--rwdir={ctl}",
        ]
        for d in rwdirs:
            argv.append(f"--rwdir={Path(d).resolve()}")
        argv += ["--exec", f"/bin/sh {shlex.quote(str(ctl / 'guest.sh'))}"]

        t0 = time.monotonic()
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, errors="replace", start_new_session=True, cwd=str(cwd_p),
            env=vng_host_env(vng),
        )
        timed_out = False
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
            _kill_group(proc)
            out, err = proc.communicate()
            err = (err or "") + f"\nvm: timed out after {timeout_s:g} s; VM killed\n"
        except BaseException:
            _kill_group(proc)
            raise
        duration = time.monotonic() - t0

        status_file = ctl / "exit_status"
        rc: int
        if timed_out:
            rc = TIMEOUT_RC
        elif status_file.is_file() and status_file.read_text().strip().lstrip("-").isdigit():
            rc = int(status_file.read_text().strip())
        else:
            rc = proc.returncode if proc.returncode != 0 else NO_STATUS_RC
            err = (err or "") + f"\nvm: the guest reported no exit status (vng exit {proc.returncode})\n"
        cp = subprocess.CompletedProcess(argv, rc, out, err)
        cp.duration_s = duration  # type: ignore[attr-defined]
        cp.timed_out = timed_out  # type: ignore[attr-defined]
        return cp
    finally:
        shutil.rmtree(ctl, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tools.vm",
        description="Run a shell command as root in a virtme-ng VM with vcan0 up.",
    )
    ap.add_argument("--timeout", type=float, default=300)
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--memory", default="2G")
    ap.add_argument("--rwdir", action="append", default=[], help="host dir the guest may write")
    ap.add_argument("--check", action="store_true", help="only say whether the VM is available")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="command (after --)")
    a = ap.parse_args(argv)
    ok, why = vm_available()
    if a.check or not ok:
        print(why, file=sys.stdout if ok else sys.stderr)
        return 0 if ok else 1
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not cmd:
        ap.error("no command given")
    r = run_in_vm(shlex.join(cmd) if len(cmd) > 1 else cmd[0], timeout_s=a.timeout,
                  cpus=a.cpus, memory=a.memory, rwdirs=a.rwdir)
    sys.stdout.write(r.stdout)
    sys.stderr.write(r.stderr)
    print(f"vm: exit {r.returncode} after {r.duration_s:.1f} s", file=sys.stderr)
    return r.returncode


if __name__ == "__main__":
    raise SystemExit(main())
