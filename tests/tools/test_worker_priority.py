"""A LocalCluster campaign worker runs at the lowest SCHED_FIFO priority where permitted, with its
threads and everything it starts after (tools.engine.worker_priority, dbc/realtime.py says why);
HIL_RUN_FIFO=0 leaves it under SCHED_OTHER. Each case in a process of its own: the policy is the
process's, and pytest's must stay as it is."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROBE = """
import json, os, threading
from tools.engine import worker_priority
gate = threading.Event()
before = threading.Thread(target=gate.wait)       # a thread started before: its policy is set too
before.start()
note = worker_priority()
pid = os.fork()
if pid == 0:
    os._exit(10 + os.sched_getscheduler(0))       # a child started after inherits it
child = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) - 10
tids = [int(t) for t in os.listdir("/proc/self/task")]
assert len(tids) == 2
gate.set()
print(json.dumps({"note": note, "policies": sorted({os.sched_getscheduler(t) for t in tids}), "child": child,
                  "priority": os.sched_getparam(0).sched_priority}))
"""


def _probe(**env):
    r = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, cwd=ROOT, timeout=60,
                       env={**os.environ, **env})
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _fifo_permitted() -> bool:
    try:
        r = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"],
                           capture_output=True, timeout=30)
        return r.returncode == 0
    except OSError:
        return False


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO is not permitted here (not root, no RLIMIT_RTPRIO)")
def test_the_worker_its_threads_and_its_children_run_at_fifo_1():
    r = _probe()
    assert r["note"] == "SCHED_FIFO priority 1"
    assert r["policies"] == [os.SCHED_FIFO] and r["priority"] == 1 and r["child"] == os.SCHED_FIFO


def test_hil_run_fifo_0_leaves_the_worker_under_sched_other():
    r = _probe(HIL_RUN_FIFO="0")
    assert r["note"] == "SCHED_OTHER (HIL_RUN_FIFO=0)"
    assert r["policies"] == [os.SCHED_OTHER] and r["child"] == os.SCHED_OTHER
