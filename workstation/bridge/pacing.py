"""A deadline scheduler: absolute deadlines on CLOCK_MONOTONIC, so periods never drift.

Sleeping "one period" after each step accumulates every overshoot; sleeping
until ``start + k * period`` does not. When the loop falls behind (this VM's
scheduler overshoots ~20 ms at p99), :meth:`DeadlineScheduler.wait` returns at
once until the loop has caught up, and after more than ``max_lag_periods`` it
gives up on the lost periods (counted as ``slips``) instead of bursting.
"""

from __future__ import annotations

import time


class DeadlineScheduler:
    def __init__(self, period_ns: int, max_lag_periods: int = 50, start_ns: int | None = None) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.period_ns = period_ns
        self.max_lag_periods = max_lag_periods
        self.next_ns = (time.monotonic_ns() if start_ns is None else start_ns) + period_ns
        self.slips = 0  # times the schedule was moved on after falling too far behind
        self.late = 0  # periods that started after their deadline

    def wait(self) -> int:
        """Sleep until the next deadline; returns how late (ns) this period starts."""
        now = time.monotonic_ns()
        if now < self.next_ns:
            time.sleep((self.next_ns - now) / 1e9)
            now = time.monotonic_ns()
        lateness = max(0, now - self.next_ns)
        if lateness > self.period_ns:
            self.late += 1
        if lateness > self.max_lag_periods * self.period_ns:
            self.slips += 1
            self.next_ns = now
        self.next_ns += self.period_ns
        return lateness

    def rebase(self) -> None:
        """Restart the schedule from now (after a pause, e.g. a lockstep wait)."""
        self.next_ns = time.monotonic_ns() + self.period_ns
