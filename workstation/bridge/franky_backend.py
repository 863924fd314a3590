"""The ``franky`` backend: a real Panda / FR3 through franky-control (libfranka).

Install with ``pip install -e .[franka]``; franky is imported only when this
backend connects, so everything else runs without it.

Every twist the bridge emits (already limited) becomes an asynchronous
``franky.CartesianVelocityMotion``; a new one pre-empts the running one
seamlessly (franky re-plans from the robot's current velocity). Each motion
holds its target only ``hold_ms``: if the bridge stalls, franky's own motion
ends and the robot stops, a second watchdog under ours. Frames: franky's twist
is expressed in the base frame O for the origin of the motion's ``ee_frame``;
we pass ``ee_frame = EE_T_F`` (configured end effector to our finger frame F),
so the twist we compute for F goes through unchanged. ``disconnect`` sends
``CartesianVelocityStopMotion`` and waits for it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from protocol.messages import PushSpec
from workstation.bridge.backend import NotConnectedError
from workstation.geometry import Pose, quat_normalize

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrankyConfig:
    """The ``[franky]`` table."""

    fci_hostname: str = ""  # robot's FCI address, e.g. "172.16.0.2" (required)
    # Global factor on the robot's own velocity/acceleration/jerk limits, (0, 1].
    relative_dynamics_factor: float = 1.0
    # Pose of our finger frame F in franky's configured end-effector frame: translation (m)
    # and quaternion xyzw. Measure it for your mount: +X of F runs along the finger to the tip.
    ee_to_finger_translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ee_to_finger_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    hold_ms: int = 50  # each velocity motion holds its target this long, then franky stops
    command_period_ms: float = 10.0  # send a new motion at most this often (franky re-plans each)
    error_poll_ms: float = 100.0  # how often the robot's error flag is read
    realtime_required: bool = True  # False: allow a kernel without PREEMPT_RT (testing only)
    recover_on_connect: bool = False  # call automatic error recovery when connecting
    stop_timeout_s: float = 5.0  # wait this long for the stop motion on disconnect

    def __post_init__(self) -> None:
        if not 0.0 < self.relative_dynamics_factor <= 1.0:
            raise ValueError(
                f"relative_dynamics_factor must be in (0, 1], got {self.relative_dynamics_factor}")
        quat_normalize(self.ee_to_finger_xyzw)
        if not all(math.isfinite(v) and abs(v) < 1.0 for v in self.ee_to_finger_translation_m):
            raise ValueError(f"ee_to_finger_translation_m must be finite and < 1 m, "
                             f"got {self.ee_to_finger_translation_m}")
        if not 1 <= self.hold_ms <= 1000:
            raise ValueError(f"hold_ms must be in [1, 1000], got {self.hold_ms}")
        if not 1.0 <= self.command_period_ms <= self.hold_ms:
            raise ValueError(f"command_period_ms must be in [1, hold_ms], got {self.command_period_ms}")
        if self.error_poll_ms <= 0 or self.stop_timeout_s <= 0:
            raise ValueError("error_poll_ms and stop_timeout_s must be > 0")


class FrankyBackend:
    name = "franky"
    simulated = False

    def __init__(self, config: FrankyConfig, robot_factory: Callable[..., Any] | None = None) -> None:
        """``robot_factory`` defaults to ``franky.Robot``; tests pass the fake next to this file."""
        self.config = config
        self._factory = robot_factory
        self._franky: Any = None
        self._robot: Any = None
        self._ee_frame: Any = None
        self._ee_T_f = np.eye(4)
        self._last_sent_ns = 0
        self._last_twist = np.zeros(6)
        self._moving = False
        self._error = ""
        self._last_poll_ns = 0
        self.motions_sent = 0

    def connect(self) -> None:
        if not self.config.fci_hostname:
            raise ValueError("franky backend: set [franky] fci_hostname (or --fci-host)")
        import franky

        self._franky = franky
        factory = self._factory or franky.Robot
        kwargs: dict[str, Any] = {
            "relative_dynamics_factor": franky.RelativeDynamicsFactor(self.config.relative_dynamics_factor)}
        if not self.config.realtime_required:
            kwargs["realtime_config"] = franky.RealtimeConfig.Ignore
        self._robot = factory(self.config.fci_hostname, **kwargs)
        if self.config.recover_on_connect and self._robot.has_errors:
            self._robot.recover_from_errors()
        t = np.asarray(self.config.ee_to_finger_translation_m, float)
        q = quat_normalize(self.config.ee_to_finger_xyzw)
        self._ee_frame = franky.Affine(t, q)
        self._ee_T_f = np.asarray(self._ee_frame.matrix, float)
        self._moving = False
        self._error = ""

    def disconnect(self) -> None:
        robot = self._robot
        if robot is None:
            return
        try:
            if self._moving:
                stop = self._franky.CartesianVelocityStopMotion(
                    self._franky.RelativeDynamicsFactor(self.config.relative_dynamics_factor))
                robot.move(stop, asynchronous=True)
            # Also when the last motion was a zero twist: let franky finish it before we let go.
            robot.join_motion(timeout=self.config.stop_timeout_s)
        except Exception as exc:  # the robot's own reflexes stop it; report and let go
            log.error("franky stop failed: %r", exc)
        finally:
            self._moving = False
            self._robot = None

    @property
    def is_connected(self) -> bool:
        return self._robot is not None

    def _require(self) -> Any:
        if self._robot is None:
            raise NotConnectedError("franky backend is not connected")
        return self._robot

    def pose(self) -> Pose:
        robot = self._require()
        ee = robot.current_cartesian_state.pose.end_effector_pose
        o_T_f = np.asarray(ee.matrix, float) @ self._ee_T_f
        pose = self._franky.Affine(o_T_f)
        p = np.asarray(pose.translation, float)
        q = quat_normalize(np.asarray(pose.quaternion, float))
        return Pose((float(p[0]), float(p[1]), float(p[2])),
                    (float(q[0]), float(q[1]), float(q[2]), float(q[3])))

    def apply_twist(self, linear_m_s: npt.NDArray[np.float64], angular_rad_s: npt.NDArray[np.float64],
                    dt_s: float) -> None:
        robot = self._require()
        if self._error:
            return
        twist = np.concatenate([np.asarray(linear_m_s, float), np.asarray(angular_rad_s, float)])
        now = time.monotonic_ns()
        zero = not np.any(twist)
        if zero and not self._moving:
            return  # at rest and asked to stay there: nothing to send
        due = now - self._last_sent_ns >= self.config.command_period_ms * 1e6
        # Going to zero is sent at once, whatever the period: a stop must never wait.
        if not due and not (zero and np.any(self._last_twist)):
            return
        f = self._franky
        motion = f.CartesianVelocityMotion(
            f.Twist(twist[:3], twist[3:]), duration=f.Duration(self.config.hold_ms),
            relative_dynamics_factor=f.RelativeDynamicsFactor(1.0), ee_frame=self._ee_frame)
        try:
            robot.move(motion, asynchronous=True)
        except Exception as exc:
            self._error = f"franky move failed: {exc}"
            log.error("%s", self._error)
            return
        self.motions_sent += 1
        self._last_sent_ns = now
        self._last_twist = twist
        self._moving = not zero

    def step(self, dt_s: float) -> None:
        self._require()

    def error(self) -> str:
        robot = self._robot
        if robot is None or self._error:
            return self._error
        now = time.monotonic_ns()
        if now - self._last_poll_ns >= self.config.error_poll_ms * 1e6:
            self._last_poll_ns = now
            try:
                robot.poll_motion()  # re-raises what went wrong inside a running motion
                if robot.has_errors:
                    self._error = f"robot reports errors: {robot.state.current_errors}"
            except Exception as exc:
                self._error = f"franky: {exc}"
        return self._error

    def on_push(self, spec: PushSpec, push_id: int) -> None:
        return None
