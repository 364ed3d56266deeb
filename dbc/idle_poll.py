"""Idle pollers: the user-space stand-in for the kernel's idle=poll (docs/timing.md §1.1).

A virtual CPU with nothing to run halts; the host then runs others on its core, and the
first work after the wake-up pays for that. Here `hil solver-bench` puts numbers on it: the
same solve 35 ms after the last takes about twice its back-to-back time when the gap is
slept, and about its back-to-back time when the gap is spun (`--spun`) or when these pollers
run (`--polled`). Real-time Linux keeps an ECU's core out of idle states with idle=poll or
/dev/cpu_dma_latency; a guest without a cpuidle driver (this VM) has neither.

IdlePoller starts one process per CPU, pinned to it at SCHED_IDLE, that spins. The kernel
runs a SCHED_IDLE task only when nothing else wants the CPU, and takes the CPU from it at
once for any other task (SCHED_OTHER or real time), so the CPU never halts and no work
waits for it. The price is that CPU's idle time: the host sees it busy. No privileges are
needed. A poller that cannot get SCHED_IDLE refuses to spin (it would compete as a normal
task) and says why; pollers die with the process that started them (PR_SET_PDEATHSIG, and
a parent check every ~0.1 s as a fallback).
"""

from __future__ import annotations

import ctypes
import os
import select
import signal
import subprocess
import sys

READY_TIMEOUT_S = 5.0
PARENT_CHECK_EVERY = 1 << 18       # spin iterations between two parent checks (~0.1 s of Python)


class IdlePoller:
    """One SCHED_IDLE spinner per CPU of `cpus` (default: the CPUs this process may run on)."""

    def __init__(self, cpus=None):
        self.cpus = sorted(cpus if cpus is not None else os.sched_getaffinity(0))
        self.procs: list[subprocess.Popen] = []
        self.note = "off"

    def start(self) -> str:
        """Start the pollers; returns what runs (the ECU summary's rt `idle_poll`)."""
        refused = []
        for cpu in self.cpus:
            p = subprocess.Popen([sys.executable, "-m", "dbc.idle_poll", str(cpu), str(os.getpid())],
                                 stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
            line = _read_line(p, READY_TIMEOUT_S)
            if line == "ok":
                self.procs.append(p)
            else:
                p.kill()
                p.wait()
                refused.append(f"cpu {cpu}: {line or 'no answer'}")
        self.note = (f"SCHED_IDLE pollers on cpu {', '.join(map(str, self.cpus))}" if not refused
                     else f"{len(self.procs)} of {len(self.cpus)} pollers ({'; '.join(refused)})")
        return self.note

    def stop(self) -> None:
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs = []

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()


def running_pollers() -> list[int]:
    """Pids of the idle pollers running on this machine (from /proc; [] where it is missing)."""
    pids = []
    try:
        entries = os.listdir("/proc")
    except OSError:
        return pids
    for name in entries:
        try:
            if name.isdigit() and b"dbc.idle_poll" in open(f"/proc/{name}/cmdline", "rb").read():
                pids.append(int(name))
        except OSError:
            pass                                 # gone meanwhile
    return pids


def _read_line(p: subprocess.Popen, timeout_s: float) -> str:
    ready, _, _ = select.select([p.stdout], [], [], timeout_s)
    return p.stdout.readline().strip() if ready else ""


def _die_with_parent() -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)           # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass                                     # the parent check below still ends it


def main(argv: list[str]) -> int:
    cpu, parent = int(argv[0]), int(argv[1])
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError) as exc:
        print(f"refused: SCHED_IDLE on cpu {cpu} not available ({getattr(exc, 'strerror', None) or exc})", flush=True)
        return 1
    _die_with_parent()
    if os.getppid() != parent:
        return 0                                 # the parent is already gone
    print("ok", flush=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    i = 0
    while True:                                  # the spin itself
        i += 1
        if i == PARENT_CHECK_EVERY:
            i = 0
            if os.getppid() != parent:
                return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
