"""A stand-in for ``franky.Robot`` (no robot here): records calls, checks them, moves a pose.

Only the robot is faked: the motions, twists, durations, dynamics factors and
affines passed to it are franky's real classes, so a test fails as soon as our
calls stop matching franky's API. Each ``move`` is checked the way a careful
robot would: a Cartesian velocity motion (not a pose, joint or torque motion:
the control type must never change while moving), asynchronous, a real
``franky.Twist`` within the Panda's Cartesian limits in m/s and rad/s, a
``Duration`` in ms, a dynamics factor in (0, 1], the configured ``ee_frame``.
A violation raises :class:`FakeRobotViolation` and is kept in ``violations``.

The pose integrates the commanded twist of the ee_frame's origin on the
monotonic clock; a motion's target is held ``duration`` ms, then it stops, as
franky's does.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import franky
import numpy as np

from workstation.bridge.limits import PANDA_ANGULAR_VELOCITY_RAD_S, PANDA_LINEAR_VELOCITY_M_S
from workstation.geometry import integrate_pose


class FakeRobotViolation(AssertionError):
    """A call the real robot (or franky) would refuse, or a command outside the limits."""


@dataclass(frozen=True)
class MoveCall:
    mono_ns: int
    kind: str  # "velocity" | "stop"
    linear_m_s: tuple[float, float, float]
    angular_rad_s: tuple[float, float, float]
    duration_ms: int
    asynchronous: bool


class FakeFrankyRobot:
    """``FakeFrankyRobot(fci_hostname, relative_dynamics_factor=...)`` like ``franky.Robot``."""

    def __init__(self, fci_hostname: str, relative_dynamics_factor: Any = None,
                 start_ee_matrix: np.ndarray | None = None, **kwargs: Any) -> None:
        if not isinstance(fci_hostname, str) or not fci_hostname:
            raise FakeRobotViolation(f"fci_hostname must be a non-empty str, got {fci_hostname!r}")
        if relative_dynamics_factor is not None and not isinstance(
                relative_dynamics_factor, franky.RelativeDynamicsFactor):
            raise FakeRobotViolation("relative_dynamics_factor must be a franky.RelativeDynamicsFactor")
        self.fci_hostname = fci_hostname
        self.kwargs = kwargs
        self.calls: list[MoveCall] = []
        self.violations: list[str] = []
        self.has_errors = False
        self.expected_ee_frame: np.ndarray | None = None  # set by a test to check frames
        self._lock = threading.Lock()
        m = np.eye(4) if start_ee_matrix is None else np.asarray(start_ee_matrix, float)
        self._ee = franky.Affine(m)
        self._ee_frame = franky.Affine()
        self._twist = np.zeros(6)
        self._hold_until_ns = 0
        self._t_ns = time.monotonic_ns()

    # -- what the backend calls ------------------------------------------------------------

    def _violate(self, why: str) -> None:
        self.violations.append(why)
        raise FakeRobotViolation(why)

    def move(self, motion: Any, asynchronous: bool = False, limit_rate: bool = False,
             cutoff_frequency: float = 100.0) -> None:
        with self._lock:
            self._integrate()
            now = time.monotonic_ns()
            if isinstance(motion, franky.CartesianVelocityStopMotion):
                self._check_rdf(motion.relative_dynamics_factor)
                self.calls.append(MoveCall(now, "stop", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, asynchronous))
                self._twist = np.zeros(6)
                return
            if not isinstance(motion, franky.CartesianVelocityMotion):
                self._violate(f"expected a Cartesian velocity motion, got {type(motion).__name__}")
            if not asynchronous:
                self._violate("velocity motions must be asynchronous so the next one can pre-empt")
            twist = motion.target.end_effector_twist
            if not isinstance(twist, franky.Twist):
                self._violate("target must carry a franky.Twist")
            lin = np.asarray(twist.linear, float)
            ang = np.asarray(twist.angular, float)
            if not (np.all(np.isfinite(lin)) and np.all(np.isfinite(ang))):
                self._violate("non-finite twist")
            if np.linalg.norm(lin) > PANDA_LINEAR_VELOCITY_M_S * (1 + 1e-9):
                self._violate(f"linear velocity {np.linalg.norm(lin):.3f} m/s above the Panda's limit")
            if np.linalg.norm(ang) > PANDA_ANGULAR_VELOCITY_RAD_S * (1 + 1e-9):
                self._violate(f"angular velocity {np.linalg.norm(ang):.3f} rad/s above the Panda's limit")
            duration = motion.duration
            if not isinstance(duration, franky.Duration) or not 1 <= duration.to_msec() <= 1000:
                self._violate(f"hold duration must be a franky.Duration of 1-1000 ms, got {duration}")
            self._check_rdf(motion.relative_dynamics_factor)
            frame = motion.ee_frame
            if not isinstance(frame, franky.Affine):
                self._violate("ee_frame must be a franky.Affine (EE -> finger frame)")
            if self.expected_ee_frame is not None and not np.allclose(
                    np.asarray(frame.matrix), self.expected_ee_frame, atol=1e-6):
                self._violate("ee_frame is not the configured EE -> finger transform")
            self._ee_frame = franky.Affine(frame)
            self._twist = np.concatenate([lin, ang])
            self._hold_until_ns = now + duration.to_msec() * 1_000_000
            self.calls.append(MoveCall(now, "velocity", (float(lin[0]), float(lin[1]), float(lin[2])),
                                       (float(ang[0]), float(ang[1]), float(ang[2])),
                                       duration.to_msec(), asynchronous))

    def _check_rdf(self, rdf: Any) -> None:
        if not isinstance(rdf, franky.RelativeDynamicsFactor):
            self._violate("relative_dynamics_factor must be a franky.RelativeDynamicsFactor")
        for v in (rdf.velocity, rdf.acceleration, rdf.jerk):
            if not 0.0 < v <= 1.0:
                self._violate(f"relative dynamics factor {v} outside (0, 1]")

    def join_motion(self, timeout: float | None = None) -> bool:
        with self._lock:
            self._integrate()
            self._twist = np.zeros(6)
        return True

    def poll_motion(self) -> bool:
        with self._lock:
            self._integrate()
            return bool(np.any(self._twist))

    def recover_from_errors(self) -> bool:
        self.has_errors = False
        return True

    @property
    def state(self) -> Any:
        class _State:
            current_errors = "fake error" if self.has_errors else "none"

        return _State()

    @property
    def current_cartesian_state(self) -> franky.CartesianState:
        with self._lock:
            self._integrate()
            ee = franky.Affine(self._ee)
            tw = franky.Twist(self._twist[:3].copy(), self._twist[3:].copy())
        return franky.CartesianState(franky.RobotPose(ee), franky.RobotVelocity(tw))

    # -- the fake's physics ------------------------------------------------------------------

    def _integrate(self) -> None:
        now = time.monotonic_ns()
        end = min(now, self._hold_until_ns) if np.any(self._twist) else now
        dt = max(0, end - self._t_ns) / 1e9
        if dt > 0 and np.any(self._twist):
            # The twist moves the ee_frame's origin (our F): integrate F, map back to the EE.
            o_t_f = np.asarray(self._ee.matrix) @ np.asarray(self._ee_frame.matrix)
            f = franky.Affine(o_t_f)
            p, q = integrate_pose(f.translation, f.quaternion, self._twist[:3], self._twist[3:], dt)
            o_t_f_new = np.asarray(franky.Affine(p, q).matrix)
            self._ee = franky.Affine(o_t_f_new @ np.linalg.inv(np.asarray(self._ee_frame.matrix)))
        if now >= self._hold_until_ns:
            self._twist = np.zeros(6)
        self._t_ns = now
