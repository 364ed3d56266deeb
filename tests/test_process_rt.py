"""Real-time policy per thread: Linux keeps SCHED_FIFO per thread, so a thread started before
set_fifo (the ECU's solver worker and receive thread) must be set explicitly; it was once left
under SCHED_OTHER and a solve was preempted by the plant and the bus server."""

import os
import threading

import pytest

from dbc.realtime import drop_realtime, set_fifo


def _fifo_permitted() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (AttributeError, PermissionError, OSError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO not permitted here")
def test_threads_started_before_set_fifo_get_the_policy_and_their_own_priority():
    release = threading.Event()
    early = threading.Thread(target=release.wait, name="early-worker", daemon=True)
    other = threading.Thread(target=release.wait, name="other", daemon=True)
    early.start()
    other.start()
    try:
        note = set_fifo(20, {"early-worker": 18})
        assert note == "SCHED_FIFO priority 20, early-worker 18"
        assert os.sched_getscheduler(early.native_id) == os.SCHED_FIFO
        assert os.sched_getparam(early.native_id).sched_priority == 18
        assert os.sched_getparam(other.native_id).sched_priority == 20
        assert os.sched_getparam(0).sched_priority == 20
        drop_realtime()
        for tid in (0, early.native_id, other.native_id):
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER
    finally:
        drop_realtime()
        release.set()
