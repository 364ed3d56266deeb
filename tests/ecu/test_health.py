"""ecu/health.py: one row per minute of the ECU's clock, counters as per-minute increments,
percentiles of that minute only, a partial last row, bounded memory."""

import math
from types import SimpleNamespace

import pytest

from ecu import health


def _counters():
    return SimpleNamespace(deadline_misses=0, fallback_cycles=0, fault_cycles=0, overruns=0, solver_failures=0)


def test_rows_per_minute_with_that_minutes_counts_and_percentiles():
    h, c = health.HealthSeries(bus=None), _counters()
    period = 0.035
    n = int(150 / period)                       # two and a half minutes
    for k in range(n):
        t = k * period
        if 60 <= t < 120 and k % 100 == 0:      # misses in the second minute only
            c.deadline_misses += 1
            c.fallback_cycles += 1
        latency = 0.004 if t >= 120 else 0.002  # the latency steps up in the third minute
        h.record(t, t + 0.002, latency, 0.001, c)
    rows = h.series()
    assert [r["minute"] for r in rows] == [0, 1, 2] and [r["partial"] for r in rows] == [False, False, True]
    assert [r["deadline_misses"] for r in rows] == [0, c.deadline_misses, 0]
    assert sum(r["cycles"] for r in rows) == n
    assert rows[0]["latency_ms_p99"] == pytest.approx(2.0) and rows[2]["latency_ms_p99"] == pytest.approx(4.0)
    assert rows[1]["period_ms_p99_dev"] < 1e-6
    assert rows[0]["rss_mb"] > 0 and rows[0]["cpu_s"] >= 0
    assert rows[0]["rx_queue_bytes_max"] is None           # no socket on this bus: not recorded, not zero


def test_a_cycle_without_a_command_leaves_no_period_and_nan_latency_is_ignored():
    h, c = health.HealthSeries(bus=None), _counters()
    h.record(0.0, 0.002, 0.002, 0.001, c)
    h.record(0.035, math.nan, math.nan, math.nan, c)
    h.record(0.070, 0.072, 0.002, 0.001, c)
    row = h.series()[0]
    assert row["cycles"] == 3 and row["latency_ms_p99"] == pytest.approx(2.0)
    assert row["period_ms_p99_dev"] == pytest.approx(35.0, abs=1e-6)   # 70 ms between the two commands


def test_rows_are_bounded(monkeypatch):
    monkeypatch.setattr(health, "MAX_WINDOWS", 3)
    h, c = health.HealthSeries(bus=None, window_s=1.0), _counters()
    for k in range(10):
        h.record(float(k), float(k), 0.002, 0.001, c)
    assert len(h.series()) == 3 and h.dropped_windows >= 6


def test_each_minute_has_the_hosts_steal_time_of_that_minute(monkeypatch):
    steal = iter([10.0, 10.0, 10.0, 10.25, 10.25])  # s since boot: minute 0 opens, closes; 1 opens, closes; 2 opens
    monkeypatch.setattr(health, "host_steal_s", lambda: next(steal))
    h, c = health.HealthSeries(bus=None, window_s=1.0), _counters()
    for k in range(3):                            # minutes 0 and 1 close; 2 is the partial one
        h.record(float(k), float(k), 0.002, 0.001, c)
    rows = h.rows
    assert [r["host_steal_ms"] for r in rows] == [0.0, 250.0]


def test_no_steal_column_is_not_recorded_rather_than_zero(monkeypatch):
    monkeypatch.setattr(health, "host_steal_s", lambda: None)
    h, c = health.HealthSeries(bus=None), _counters()
    h.record(0.0, 0.002, 0.002, 0.001, c)
    assert h.series()[0]["host_steal_ms"] is None
