"""Real-time settings of the ECU process, each applied where permitted and reported.

SCHED_FIFO and CPU affinity need privileges and a Linux kernel; where they are not
available the process runs under SCHED_OTHER and says so. GC: everything allocated
during start-up is frozen (gc.freeze) and automatic collection is off; the runtime
collects the young generation only in cycle slack (openpilot's real-time processes disable
gc with no collection at all; we keep a bounded one; docs/timing.md).
"""

import gc
import os
import sys

from dbc.process import RT_PRIORITY_ECU, rss_bytes, set_fifo, thread_ids  # noqa: F401  (rss_bytes: one implementation for ECU and plant)

SWITCH_INTERVAL_S = 0.0005   # GIL hand-over bound: the scheduler thread gets the GIL within 0.5 ms
# below the scheduler (it must preempt a solve to send the fallback on time), above the plant
# and the bus server (a solve must not wait for them): scheduler 50, solver 49, receive 48
SOLVER_PRIORITY_BELOW = 1
RX_PRIORITY_BELOW = 2


def apply(priority: int | None = RT_PRIORITY_ECU, cpus: list[int] | None = None) -> dict:
    notes = {}
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    notes["gil_switch_interval_s"] = SWITCH_INTERVAL_S
    if priority:
        notes["sched"] = set_fifo(priority, {"ecu-solver": max(priority - SOLVER_PRIORITY_BELOW, 1),
                                             "ecu-rx": max(priority - RX_PRIORITY_BELOW, 1)})
    else:
        notes["sched"] = "SCHED_OTHER (real-time priority not requested)"
    if cpus:
        try:
            for tid in thread_ids():           # per thread, like the policy
                os.sched_setaffinity(tid, set(cpus))
            notes["affinity"] = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError) as exc:
            notes["affinity"] = f"not set ({getattr(exc, 'strerror', None) or exc})"
    else:
        notes["affinity"] = "all cores (no --cpu given)"
    return notes


def freeze_gc() -> None:
    gc.collect()
    gc.freeze()
    gc.disable()
