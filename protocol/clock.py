"""Clocks and the NTP-style offset estimate.

The finger stamps exposures on its own clocks; the workstation maps them onto
its wall clock with the classic four-timestamp exchange (RFC 5905, section 8):

    t1 client send, t2 server receive, t3 server send, t4 client receive
    offset = ((t2 - t1) + (t3 - t4)) / 2      (server clock - client clock)
    delay  = (t4 - t1) - (t3 - t2)            (round trip minus server time)

The true offset lies within ``offset +/- delay/2``, so the estimator keeps the
minimum-delay sample of a sliding window: the one with the tightest bound.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass


def mono_ns() -> int:
    """CLOCK_MONOTONIC in integer nanoseconds."""
    return time.monotonic_ns()


def wall_ns() -> int:
    """CLOCK_REALTIME in integer nanoseconds."""
    return time.time_ns()


@dataclass(frozen=True)
class ClockSample:
    """One four-timestamp exchange, all in nanoseconds."""

    t1_ns: int
    t2_ns: int
    t3_ns: int
    t4_ns: int

    def __post_init__(self) -> None:
        if self.t4_ns < self.t1_ns:
            raise ValueError("t4 (client receive) precedes t1 (client send)")
        if self.t3_ns < self.t2_ns:
            raise ValueError("t3 (server send) precedes t2 (server receive)")

    @property
    def offset_ns(self) -> float:
        """Server clock minus client clock."""
        return ((self.t2_ns - self.t1_ns) + (self.t3_ns - self.t4_ns)) / 2.0

    @property
    def delay_ns(self) -> int:
        """Round-trip network delay; never negative for a consistent sample."""
        return max(0, (self.t4_ns - self.t1_ns) - (self.t3_ns - self.t2_ns))


@dataclass(frozen=True)
class OffsetEstimate:
    offset_ns: float  # server (finger) clock minus client (workstation) clock
    error_bound_ns: float  # |true offset - offset_ns| <= this (delay / 2)
    samples: int


class OffsetEstimator:
    """Keeps the minimum-delay sample over the last ``window`` exchanges."""

    def __init__(self, window: int = 32) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._samples: deque[ClockSample] = deque(maxlen=window)

    def add(self, sample: ClockSample) -> OffsetEstimate:
        self._samples.append(sample)
        estimate = self.estimate()
        assert estimate is not None
        return estimate

    def estimate(self) -> OffsetEstimate | None:
        if not self._samples:
            return None
        best = min(self._samples, key=lambda s: s.delay_ns)
        return OffsetEstimate(best.offset_ns, best.delay_ns / 2.0, len(self._samples))

    def to_local_ns(self, remote_ns: int) -> int:
        """Map a server-clock stamp onto the client clock (needs one sample)."""
        estimate = self.estimate()
        if estimate is None:
            raise RuntimeError("no clock sample yet")
        return round(remote_ns - estimate.offset_ns)
