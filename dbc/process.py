"""What every bus process (ECU, plant) does the same way at its edges: SIGINT/SIGTERM are
normal stops, and the stop summary goes to stdout as one JSON line (and to a file)."""

import json
import os
import signal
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
