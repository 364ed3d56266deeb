"""Absolute-deadline cycle clock: tick k is at t0 + k * period on CLOCK_MONOTONIC.

Never t_prev + period (no drift). The wait sleeps until shortly before the tick and
spins the rest (time.sleep alone overshoots by 50-100 us and more under load). A tick
that wakes late is reported with its lateness; a slot that was missed entirely is
skipped and counted, never queued, so there is no burst catch-up after a stall (as openpilot's
RateKeeper resynchronises; docs/timing.md §1).
"""

import time
from dataclasses import dataclass

SPIN_S = 0.0004          # spin this long before the tick: covers sleep overshoot on an idle 2-core box


@dataclass(frozen=True)
class Tick:
    k: int                # cycle index since t0
    tick_s: float         # the absolute deadline t0 + k * period
    woke_s: float         # when the wait returned
    skipped: int          # whole slots skipped before this one (we woke after their end)

    @property
    def lateness_s(self) -> float:
        return self.woke_s - self.tick_s


def sleep_until(target_s: float, spin_s: float = SPIN_S, clock=time.monotonic) -> None:
    """Sleep, then spin the last `spin_s`, until the monotonic time `target_s`."""
    remaining = target_s - clock()
    if remaining > spin_s:
        time.sleep(remaining - spin_s)
    while clock() < target_s:
        pass


class CycleClock:
    def __init__(self, period_s: float, spin_s: float = SPIN_S, clock=time.monotonic):
        self.period_s = period_s
        self.spin_s = spin_s
        self.clock = clock
        self.t0 = None
        self.k = 0

    def start(self, t0: float | None = None) -> None:
        self.t0 = self.clock() if t0 is None else t0
        self.k = 0

    def wait_next(self) -> Tick:
        """Block until the next due tick and return it."""
        clock = self.clock
        now = clock()
        skipped = 0
        target = self.t0 + self.k * self.period_s
        if now >= target + self.period_s:              # the whole slot has passed: skip to the current one
            k_now = int((now - self.t0) / self.period_s)
            skipped = k_now - self.k
            self.k = k_now
            target = self.t0 + self.k * self.period_s
        sleep_until(target, self.spin_s, clock)
        tick = Tick(self.k, target, clock(), skipped)
        self.k += 1
        return tick
