"""dbc/realtime.py: the host steal time read from /proc/stat (the soak's attribution of misses)."""

import os

from dbc import realtime


def test_host_steal_is_the_eighth_cpu_column_in_seconds(tmp_path):
    stat = tmp_path / "stat"
    ticks = os.sysconf("SC_CLK_TCK")
    stat.write_text(f"cpu  2116457 102816 298518 1534464 6747 0 65433 {3 * ticks} 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")
    assert realtime.host_steal_s(str(stat)) == 3.0
    stat.write_text("cpu  1 2 3 4\n")                     # an old kernel without the column
    assert realtime.host_steal_s(str(stat)) is None
    assert realtime.host_steal_s(str(tmp_path / "missing")) is None


def test_lock_memory_locks_every_page_or_says_why_not():
    """In a child process (the lock would stay on the test runner): where mlockall is permitted the
    kernel reports the whole resident set locked (VmLck), else the note says why."""
    import subprocess
    import sys
    code = ("from dbc.realtime import lock_memory; note = lock_memory(); "
            "lck = [l for l in open('/proc/self/status') if l.startswith('VmLck')][0].split()[1]; print(note, '|', lck)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    note, locked_kb = out.split(" | ")
    if note == "memory locked (mlockall)":
        assert int(locked_kb) > 10_000                   # the interpreter and its libraries, tens of MB
    else:
        assert note.startswith("memory not locked (") and int(locked_kb) == 0
