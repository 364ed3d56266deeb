"""Idle pollers (dbc.idle_poll): a SCHED_IDLE spinner per CPU that never holds up other work,
refuses to spin where it cannot be SCHED_IDLE, and never outlives the process that started it."""

import os
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from dbc.idle_poll import IdlePoller

pytestmark = pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling policies only")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_one_poller_per_cpu_at_sched_idle_pinned_and_gone_after_stop():
    cpus = sorted(os.sched_getaffinity(0))
    with IdlePoller(cpus) as poller:
        assert poller.note == f"SCHED_IDLE pollers on cpu {', '.join(map(str, cpus))}"
        pids = [p.pid for p in poller.procs]
        assert len(pids) == len(cpus)
        for pid, cpu in zip(pids, cpus):
            assert os.sched_getscheduler(pid) == os.SCHED_IDLE and os.sched_getaffinity(pid) == {cpu}
    assert poller.procs == [] and not any(_alive(pid) for pid in pids)


def test_a_busy_thread_on_the_polled_cpu_gets_the_cpu():
    """The poller spins only when nothing else wants the CPU: a busy SCHED_OTHER thread pinned
    next to it gets nearly all of its wall time."""
    cpu = min(os.sched_getaffinity(0))
    got = {}

    def busy():
        os.sched_setaffinity(0, {cpu})
        t0, c0 = time.monotonic(), time.thread_time()
        while time.monotonic() - t0 < 0.5:
            pass
        got["share"] = (time.thread_time() - c0) / (time.monotonic() - t0)

    with IdlePoller([cpu]):
        t = threading.Thread(target=busy)
        t.start()
        t.join()
    assert got["share"] > 0.8


def test_a_poller_that_cannot_be_placed_refuses_to_spin_and_says_why():
    bad_cpu = 4096                          # no such CPU: the affinity call fails before any spinning
    r = subprocess.run([sys.executable, "-m", "dbc.idle_poll", str(bad_cpu), str(os.getpid())],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and r.stdout.startswith(f"refused: SCHED_IDLE on cpu {bad_cpu} not available")
    poller = IdlePoller([bad_cpu])
    note = poller.start()
    assert poller.procs == [] and note.startswith(f"0 of 1 pollers (cpu {bad_cpu}: refused:")


def test_pollers_die_with_the_process_that_started_them():
    code = textwrap.dedent("""
        import os, sys
        from dbc.idle_poll import IdlePoller
        p = IdlePoller()
        p.start()
        print(" ".join(str(q.pid) for q in p.procs), flush=True)
        os._exit(0)                         # no stop(): the pollers must end by themselves
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30).stdout
    pids = [int(x) for x in out.split()]
    assert pids
    deadline = time.monotonic() + 5.0
    while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in pids)
