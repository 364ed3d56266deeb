"""What every bus process (ECU, plant) does the same way at its edges: SIGINT/SIGTERM are
normal stops, and the stop summary goes to stdout as one JSON line (and to a file)."""

import json
import os
import signal

# SCHED_FIFO priorities where permitted: the ECU above the plant above the loopback bus server
# (all sleep-driven; a real-time bus should not delay or mis-stamp frames under load either)
RT_PRIORITY_ECU = 50
RT_PRIORITY_PLANT = 45
RT_PRIORITY_BUS = 40


def set_fifo(priority: int) -> str:
    """SCHED_FIFO at `priority` for this process (threads started later inherit it), where permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO priority {priority}"
    except (AttributeError, PermissionError, OSError) as exc:
        return f"SCHED_OTHER (SCHED_FIFO not permitted: {getattr(exc, 'strerror', None) or exc})"


def stop_on_signals(target) -> None:
    """SIGINT and SIGTERM set `target.stop_requested`; the process's loop ends at its next check."""
    def _stop(signum, frame):
        target.stop_requested = True
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)


def drop_realtime() -> None:
    """Back to SCHED_OTHER, for the work after the real-time part (files, summaries)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, PermissionError, OSError):
        pass


def emit_summary(summary: dict, path: str | None = None) -> None:
    text = json.dumps(summary)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")
    print(text, flush=True)
