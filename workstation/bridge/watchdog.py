"""Which residual yaw rate is in force now: command validation, timing and expiry.

Every :class:`protocol.YawCommand` is checked at the receiver. In lockstep a
command takes effect at its ``stamp_wall_ns`` on the sim clock (that is how the
controller's compute latency becomes a delay); otherwise (``apply_on_receipt``)
it takes effect when it arrives. Either way it lapses ``valid_for_ms`` after
its stamp; a lapsed command, one with ``valid_for_ms <= 0``, or no
command at all means a target of zero, which the yaw tracker reaches within its
limits. Non-finite or absurd rates are rejected and also force the target to zero:
a controller that sends nonsense is not one to keep obeying.

Thread-safe: commands arrive on a Zenoh callback thread, the motion loop reads.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from dataclasses import dataclass, field

from protocol.messages import YawCommand


@dataclass
class WatchdogStats:
    accepted: int = 0
    rejected: int = 0  # non-finite, absurd, wrong robot, too far in the future
    stale: int = 0  # older than the command already in force
    expired: int = 0  # times the command in force lapsed before a new one came
    clamped: int = 0  # finite rates above the yaw limit, clamped
    last_reject: str = ""


@dataclass(order=True)
class _Pending:
    stamp_ns: int
    seq: int
    cmd: YawCommand = field(compare=False)


class CommandWatchdog:
    def __init__(self, robot_id: str, yaw_limit_rad_s: float, absurd_rad_s: float,
                 max_future_ms: float = 2000.0, max_pending: int = 64, apply_on_receipt: bool = True) -> None:
        self.robot_id = robot_id
        self.apply_on_receipt = apply_on_receipt
        self.yaw_limit_rad_s = yaw_limit_rad_s
        self.absurd_rad_s = absurd_rad_s
        self.max_future_ns = int(max_future_ms * 1e6)
        self.max_pending = max_pending
        self.stats = WatchdogStats()
        self._lock = threading.Lock()
        self._pending: list[_Pending] = []
        self._active: YawCommand | None = None
        self._active_until_ns = 0
        self._expired_flag = True
        self._pivot = 0.5
        self._answers: deque[int] = deque(maxlen=256)  # frame_capture_wall_ns of recent commands

    @property
    def pivot(self) -> float:
        """Pivot s of the command in force (or the last one): the decay turns about it too."""
        return self._pivot

    @property
    def active(self) -> YawCommand | None:
        return self._active

    def answered(self, frame_capture_wall_ns: int) -> bool:
        """Whether a command for this robot answering that frame has arrived (lockstep)."""
        with self._lock:
            return frame_capture_wall_ns in self._answers

    def submit(self, cmd: YawCommand, now_ns: int) -> str:
        """Queue a command; returns "" when accepted, else why it was rejected."""
        reason = ""
        if cmd.robot_id == self.robot_id and cmd.frame_capture_wall_ns > 0:
            with self._lock:
                # Even a rejected command answers its frame: the controller did reply.
                self._answers.append(cmd.frame_capture_wall_ns)
        if cmd.robot_id != self.robot_id:
            reason = f"command for robot {cmd.robot_id!r}, this is {self.robot_id!r}"
        elif not math.isfinite(cmd.yaw_rate_rad_s) or not math.isfinite(cmd.valid_for_ms):
            reason = "non-finite yaw rate or validity"
        elif abs(cmd.yaw_rate_rad_s) > self.absurd_rad_s:
            reason = f"|yaw rate| {cmd.yaw_rate_rad_s:.3g} rad/s is absurd (> {self.absurd_rad_s})"
        elif cmd.stamp_wall_ns > now_ns + self.max_future_ns:
            reason = "stamped too far in the future"
        with self._lock:
            if reason:
                self.stats.rejected += 1
                self.stats.last_reject = reason
                # Nonsense from the controller stops the correction at once (still within limits).
                self._active = None
                self._pending.clear()
                return reason
            if self._active is not None and cmd.stamp_wall_ns < self._active.stamp_wall_ns:
                self.stats.stale += 1
                return "stale"
            if abs(cmd.yaw_rate_rad_s) > self.yaw_limit_rad_s:
                self.stats.clamped += 1
            self.stats.accepted += 1
            effective = min(cmd.stamp_wall_ns, now_ns) if self.apply_on_receipt else cmd.stamp_wall_ns
            bisect.insort(self._pending, _Pending(effective, cmd.seq, cmd))
            del self._pending[:-self.max_pending]
        return ""

    def target(self, now_ns: int) -> float:
        """The yaw-rate target at ``now_ns`` (clamped to the yaw limit; 0 when none is valid)."""
        with self._lock:
            while self._pending and self._pending[0].stamp_ns <= now_ns:
                nxt = self._pending.pop(0).cmd
                if self._active is None or nxt.stamp_wall_ns >= self._active.stamp_wall_ns:
                    self._active = nxt
                    self._active_until_ns = nxt.stamp_wall_ns + int(nxt.valid_for_ms * 1e6)
                    self._pivot = nxt.pivot
                    self._expired_flag = nxt.valid_for_ms <= 0
            cmd = self._active
            if cmd is None:
                return 0.0
            if cmd.valid_for_ms <= 0 or now_ns > self._active_until_ns:
                if not self._expired_flag:
                    self.stats.expired += 1
                    self._expired_flag = True
                return 0.0
            return max(-self.yaw_limit_rad_s, min(self.yaw_limit_rad_s, cmd.yaw_rate_rad_s))

    def clear(self) -> None:
        """Forget every command (a new push starts from no correction)."""
        with self._lock:
            self._pending.clear()
            self._active = None
            self._expired_flag = True
