"""What every bus process (ECU, plant) does the same way at its edges: SIGINT/SIGTERM are
normal stops, and the stop summary goes to stdout as one JSON line (and to a file)."""

import json
import os
import signal
import struct
import threading

# SCHED_FIFO priorities where permitted (all sleep-driven): the ECU (scheduler 50, solver 49,
# receive 48, ecu/rt.py), then the loopback bus server, then the plant. The server stands in for
# bus hardware, which neither waits for the plant nor delays a frame while the plant computes;
# it time-stamps the frames of the trace. Below the plant (40) its queueing showed in the
# command rhythm on the bus: `hil timing-bench`, 5 runs per set, period p99 deviation on the
# bus 0.78 / 0.56 ms (medians of two sets) at 40 against 0.23 / 0.59 ms at 47.
RT_PRIORITY_ECU = 50
RT_PRIORITY_BUS = 47
RT_PRIORITY_PLANT = 45


def rss_bytes() -> int:
    """Resident memory of this process (0 where /proc is missing): a long run must not grow."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


def socket_queue_bytes(bus) -> dict:
    """Bytes waiting in the bus socket's receive and send queues (FIONREAD / TIOCOUTQ): a
    receiver that falls behind over a long run shows as a growing rx backlog. {} where the bus
    has no socket (in-process virtual bus) or the ioctl is not there."""
    import fcntl
    import termios
    inner = getattr(bus, "_inner", bus)          # dbc.bus.ResilientBus wraps the python-can bus
    sock = getattr(inner, "socket", None)
    if sock is None:
        return {}
    out = {}
    try:
        fd = sock.fileno()
        for key, request in (("rx", termios.FIONREAD), ("tx", termios.TIOCOUTQ)):
            out[key] = struct.unpack("i", fcntl.ioctl(fd, request, b"\0\0\0\0"))[0]
    except (OSError, ValueError):
        return {}
    return out


def thread_ids() -> list[int]:
    """Kernel ids of this process's threads (0, the calling thread, where /proc is missing)."""
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return [0]


def set_fifo(priority: int, per_thread: dict | None = None) -> str:
    """SCHED_FIFO at `priority` for every thread of this process, where permitted; `per_thread`
    maps thread names to their own priority. Linux keeps the policy per thread, so a thread
    started before this call (a receive thread, a solver worker) would otherwise stay under
    SCHED_OTHER and be preempted by every lower-priority real-time process; threads started
    later inherit the caller's."""
    per_thread = per_thread or {}
    names = {t.native_id: t.name for t in threading.enumerate()}
    try:
        for tid in thread_ids():
            prio = per_thread.get(names.get(tid), priority)
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
    except (AttributeError, PermissionError, OSError) as exc:
        return f"SCHED_OTHER (SCHED_FIFO not permitted: {getattr(exc, 'strerror', None) or exc})"
    own = "".join(f", {name} {prio}" for name, prio in per_thread.items() if name in names.values())
    return f"SCHED_FIFO priority {priority}{own}"


def stop_on_signals(target) -> None:
    """SIGINT and SIGTERM set `target.stop_requested`; the process's loop ends at its next check."""
    def _stop(signum, frame):
        target.stop_requested = True
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)


def drop_realtime() -> None:
    """Every thread back to SCHED_OTHER, for the work after the real-time part (files, summaries)."""
    for tid in thread_ids():
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, PermissionError, OSError):
            pass


def emit_summary(summary: dict, path: str | None = None) -> None:
    text = json.dumps(summary)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")
    print(text, flush=True)
