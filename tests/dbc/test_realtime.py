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
