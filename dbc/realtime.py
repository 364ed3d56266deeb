"""Real-time settings of the bus processes (ECU, plant, loopback server, fault gateway), each
applied where permitted and reported, in one place (as openpilot's common/realtime).

SCHED_FIFO and CPU affinity need privileges and a Linux kernel; where they are not available
the process runs under SCHED_OTHER and says so. GC: everything allocated during start-up is
frozen (gc.freeze) and automatic collection is off; the ECU collects the young generation
only in cycle slack (openpilot's real-time processes disable gc with no collection at all; we
keep a bounded one; docs/timing.md).
"""

import gc
import os
import sys
import threading

# SCHED_FIFO priorities where permitted (all sleep-driven): the ECU (scheduler 50, solver 49,
# receive 48), then the loopback bus server, then the plant. The server stands in for
# bus hardware, which neither waits for the plant nor delays a frame while the plant computes;
# it time-stamps the frames of the trace. Below the plant (40) its queueing showed in the
# command rhythm on the bus: `hil timing-bench`, 5 runs per set, period p99 deviation on the
# bus 0.78 / 0.56 ms (medians of two sets) at 40 against 0.23 / 0.59 ms at 47.
RT_PRIORITY_ECU = 50
RT_PRIORITY_BUS = 47
RT_PRIORITY_PLANT = 45
# the ECU's threads below its scheduler (it must preempt a solve to send the fallback on time),
# above the plant and the bus server (a solve must not wait for them)
SOLVER_PRIORITY_BELOW = 1
RX_PRIORITY_BELOW = 2
# a LocalCluster campaign worker, its threads and the run processes it forks (tools/engine.py): the
# lowest SCHED_FIFO priority, under every real-time one above. A lockstep run is a chain (plant -> bus
# -> ECU -> bus -> plant, then the worker's session thread and analysis) whose parts hand each step on
# and block; under SCHED_OTHER a woken one waits for the running task's time slice (EEVDF), and with
# two runs on two cores that wait came at every hop. Equal FIFO priorities never preempt each other,
# and each part blocks within milliseconds. The whole worker, not only the run processes: its own
# thread (session, analysis) is on the chain too, and left under SCHED_OTHER it waited instead.
# `hil campaign --set all`, two workers: 74.5-78.3 s at SCHED_OTHER, 51.4-63.0 s at FIFO 1.
RT_PRIORITY_CAMPAIGN_RUN = 1
SWITCH_INTERVAL_S = 0.0005   # GIL hand-over bound: the scheduler thread gets the GIL within 0.5 ms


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


def drop_realtime() -> None:
    """Every thread back to SCHED_OTHER, for the work after the real-time part (files, summaries)."""
    for tid in thread_ids():
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, PermissionError, OSError):
            pass


def apply_ecu(priority: int | None = RT_PRIORITY_ECU, cpus: list[int] | None = None) -> dict:
    """The ECU's settings: GIL switch interval, SCHED_FIFO for the scheduler, solver and receive
    threads, CPU affinity; returns what was applied (the summary's `rt`)."""
    notes = {}
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    notes["gil_switch_interval_s"] = SWITCH_INTERVAL_S
    if priority:
        notes["sched"] = set_fifo(priority, {"ecu-solver": max(priority - SOLVER_PRIORITY_BELOW, 1),
                                             "ecu-rx": max(priority - RX_PRIORITY_BELOW, 1)})
        notes["memory"] = lock_memory()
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


def rss_bytes() -> int:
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
    import struct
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


def host_steal_s(path: str = "/proc/stat") -> float | None:
    """CPU time the hypervisor ran something else while this machine's vCPUs were ready to run,
    summed over the vCPUs since boot (the `steal` column of /proc/stat, in clock ticks), in s.
    A real-time process in a VM can do nothing against it; the health series records it per minute
    so that a deadline miss in a minute with steal is told apart from one of the ECU's own
    (docs/timing.md). None where /proc/stat is missing or has no steal column."""
    try:
        with open(path) as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK") if fields[0] == "cpu" else None
    except (OSError, IndexError, ValueError):
        return None


MCL_CURRENT, MCL_FUTURE = 1, 2     # <sys/mman.h>


def lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE) where permitted: every page of the process made resident now
    and never reclaimed, so that no cycle waits for a page fault (the usual practice of real-time
    Linux processes, as cyclictest -m). Without it the kernel may drop a cold page, a code path
    run once a minute or the solver's library, and the next touch reads it back from disk: some
    VMs reclaim cold memory on their own (DAMON's pageout scheme). Needs CAP_IPC_LOCK or a large
    enough RLIMIT_MEMLOCK; otherwise the process runs unlocked and says so (docs/timing.md)."""
    import ctypes
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            return f"memory not locked (mlockall: {os.strerror(ctypes.get_errno())})"
    except (OSError, AttributeError) as exc:
        return f"memory not locked ({exc})"
    return "memory locked (mlockall)"
