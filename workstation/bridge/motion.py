"""The motion generator every backend shares: reference push + residual yaw, limited.

One call per control period (:meth:`MotionGenerator.step`) turns the active
:class:`protocol.PushSpec`, the latest :class:`protocol.YawCommand` (via the
:class:`~workstation.bridge.watchdog.CommandWatchdog`) and the limits into one
base-frame twist of the finger frame F:

- the *reference*: ``linear`` moves F along base Y; ``circular`` also rises
  along Z and rotates about base X, every axis on the same minimum-time
  bang-bang profile (thesis ch. 6: "a bang-bang reference for translation along
  Y, Z, and rotation W_x"). The bang-bang acceleration switches through short
  jerk ramps (:data:`JERK_RAMP_FRACTION` of the push each), so the profile starts
  and ends at zero velocity *and* acceleration and a jerk-limited robot follows it
  exactly;
- the *residual yaw* A_t about base Z through the pivot point s on the finger
  axis: F's origin gets ``v = -omega x r`` (r from F's origin to the pivot), so the
  pivot stays still and the finger turns about the stem's contact line;
- the *limits*: the yaw rate has its own jerk-limited tracker, the summed twist
  goes through the Panda-limit :class:`~workstation.bridge.limits.TwistLimiter`.

:func:`planned_poses` gives the reference's future poses from the current pose,
which the controller feeds to the TFM as the planned actions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from protocol.messages import PushSpec
from workstation.bridge.limits import JerkLimitedTracker, Limits, TwistLimiter
from workstation.bridge.watchdog import CommandWatchdog
from workstation.geometry import (
    Vec,
    point_on_axis,
    pose6,
    quat_from_axis_angle,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
)

#: Each jerk ramp of the bang-bang profile lasts this fraction of the push. Part of the
#: reference's definition (the controller plans with the same profile), so not a setting.
JERK_RAMP_FRACTION = 0.05

_X = np.array([1.0, 0.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


@lru_cache(maxsize=4)
def _segments(r: float) -> tuple[tuple[tuple[float, float, float, float, float], ...], float]:
    """Constant-jerk segments of the unit profile (duration 1, peak acceleration 1).

    Returns ``((u0, p0, v0, a0, jerk), ...)`` per segment and the end position,
    used to normalise the profile to a unit displacement.
    """
    if not 0.0 < r <= 0.25:
        raise ValueError(f"jerk ramp fraction must be in (0, 0.25], got {r}")
    plan = ((r, 1.0 / r), (0.5 - 2 * r, 0.0), (2 * r, -1.0 / r), (0.5 - 2 * r, 0.0), (r, 1.0 / r))
    u = p = v = a = 0.0
    out = []
    for dur, jerk in plan:
        out.append((u, p, v, a, jerk))
        p, v, a = (p + v * dur + a * dur**2 / 2 + jerk * dur**3 / 6,
                   v + a * dur + jerk * dur**2 / 2, a + jerk * dur)
        u += dur
    return tuple(out), p


def unit_profile(u: float, r: float = JERK_RAMP_FRACTION) -> tuple[float, float, float, float]:
    """(position, velocity, acceleration, jerk) of the unit profile at phase u in [0, 1].

    Position goes 0 -> 1 as u goes 0 -> 1; derivatives are with respect to u.
    Outside [0, 1] the profile rests at its end points.
    """
    segs, end = _segments(r)
    if u <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0, 0.0
    seg = segs[0]
    for candidate in segs:
        if candidate[0] <= u:
            seg = candidate
    u0, p0, v0, a0, jerk = seg
    d = u - u0
    p = p0 + v0 * d + a0 * d * d / 2 + jerk * d**3 / 6
    v = v0 + a0 * d + jerk * d * d / 2
    a = a0 + jerk * d
    return p / end, v / end, a / end, jerk / end


def _axes(spec: PushSpec) -> tuple[Vec, Vec]:
    """Total displacement (m) and rotation vector (rad) of the push, base frame."""
    lin = np.array([0.0, spec.direction * spec.distance_m, spec.rise_m])
    ang = spec.roll_rad * _X
    return lin, ang


def reference_twist(spec: PushSpec, t_s: float) -> tuple[Vec, Vec]:
    """Reference linear (m/s) and angular (rad/s) velocity of F at push time t_s."""
    _, ds, _, _ = unit_profile(t_s / spec.duration_s)
    lin, ang = _axes(spec)
    return lin * (ds / spec.duration_s), ang * (ds / spec.duration_s)


def reference_peaks(spec: PushSpec) -> tuple[float, float, float, float, float, float]:
    """Peak (linear v, a, j, angular v, a, j) of a push's reference profile."""
    r = JERK_RAMP_FRACTION
    _, end = _segments(r)
    v_peak, a_peak, j_peak = unit_profile(0.5, r)[1], 1.0 / end, 1.0 / (r * end)
    lin, ang = _axes(spec)
    t = spec.duration_s
    ln, an = float(np.linalg.norm(lin)), float(np.linalg.norm(ang))
    return (ln * v_peak / t, ln * a_peak / t**2, ln * j_peak / t**3,
            an * v_peak / t, an * a_peak / t**2, an * j_peak / t**3)


def check_push(spec: PushSpec, limits: Limits) -> str:
    """Why the reference of ``spec`` would break ``limits``, or "" when it is fine."""
    lv, la, lj, av, aa, aj = reference_peaks(spec)
    checks = (
        (lv, limits.push_speed_m_s, "peak speed", "m/s"),
        (la, limits.linear_acceleration_m_s2, "peak acceleration", "m/s^2"),
        (lj, limits.linear_jerk_m_s3, "peak jerk", "m/s^3"),
        (av, limits.angular_velocity_rad_s, "peak angular velocity", "rad/s"),
        (aa, limits.angular_acceleration_rad_s2, "peak angular acceleration", "rad/s^2"),
        (aj, limits.angular_jerk_rad_s3, "peak angular jerk", "rad/s^3"),
    )
    for value, cap, what, unit in checks:
        if value > cap:
            return f"{what} {value:.3g} {unit} exceeds the limit {cap:.3g} {unit}"
    return ""


def planned_poses(position: Sequence[float] | Vec, orientation_xyzw: Sequence[float] | Vec,
                  spec: PushSpec, push_t_s: float,
                  offsets_s: Sequence[float] | Vec) -> tuple[Vec, Vec]:
    """Reference poses of F at ``push_t_s + offset`` for each offset, from the current pose.

    Reference only (no residual yaw): the displacement the push profile still has
    to make between now and each future time is added to the current pose, so the
    plan stays anchored to where the robot actually is. Times past the end of the
    push give the end pose. Returns positions (N, 3) and quaternions xyzw (N, 4).
    """
    p0 = np.asarray(position, float)
    q0 = quat_normalize(orientation_xyzw)
    lin, ang = _axes(spec)
    roll = float(np.linalg.norm(ang))
    axis = ang / roll if roll > 0 else _X
    s_now = unit_profile(push_t_s / spec.duration_s)[0]
    offs = np.asarray(offsets_s, float).reshape(-1)
    positions = np.empty((offs.size, 3))
    quats = np.empty((offs.size, 4))
    for i, off in enumerate(offs):
        delta = unit_profile((push_t_s + float(off)) / spec.duration_s)[0] - s_now
        positions[i] = p0 + lin * delta
        quats[i] = quat_normalize(quat_multiply(quat_from_axis_angle(axis, roll * delta), q0))
    return positions, quats


def planned_poses6(position: Sequence[float] | Vec, orientation_xyzw: Sequence[float] | Vec,
                   spec: PushSpec, push_t_s: float, offsets_s: Sequence[float] | Vec) -> Vec:
    """:func:`planned_poses` as the models' 6-D poses (x, y, z, yaw, pitch, roll): (N, 6)."""
    pos, quats = planned_poses(position, orientation_xyzw, spec, push_t_s, offsets_s)
    return np.stack([pose6(p, q) for p, q in zip(pos, quats, strict=True)])


def pivot_velocity(yaw_rate_rad_s: float, orientation_xyzw: Vec, pivot_s: float) -> Vec:
    """Velocity of F's origin that keeps the pivot still while F turns about base Z.

    r is the vector from F's origin to the pivot (base frame); a rigid body turning
    with omega about an axis through the pivot moves its origin at -omega x r.
    """
    r = quat_to_matrix(orientation_xyzw) @ point_on_axis(pivot_s)
    return np.asarray(-np.cross(yaw_rate_rad_s * _Z, r), float)


@dataclass(frozen=True)
class MotionOutput:
    """What the generator commands for one control period (after limits)."""

    linear_m_s: Vec
    angular_rad_s: Vec
    yaw_rate_rad_s: float  # the residual yaw rate inside that twist
    phase: str  # PUSH_PHASES
    push_t_s: float


class MotionGenerator:
    """Reference push + residual yaw + limits, one twist per control period.

    Phases: ``idle`` (no push yet), ``pushing`` (reference running, yaw applied),
    ``stopping`` (a stop was requested: the reference and the yaw ramp out),
    ``done`` (at rest after a push or a stop), ``error`` (the backend reported an
    error: ramped out like a stop, then latched). The residual yaw is only applied while
    pushing: an idle robot does not move on a stray command.
    """

    def __init__(self, limits: Limits, watchdog: CommandWatchdog, dt_s: float,
                 stop_time_s: float = 0.2) -> None:
        if not (0.0 < dt_s <= 0.1):
            raise ValueError(f"dt_s must be in (0, 0.1], got {dt_s}")
        self.limits = limits
        self.watchdog = watchdog
        self.dt_s = dt_s
        self.stop_time_s = stop_time_s
        self.limiter = TwistLimiter(limits)
        self.yaw = JerkLimitedTracker(limits.yaw_rate_rad_s, limits.yaw_acceleration_rad_s2,
                                      limits.yaw_jerk_rad_s3, dim=1)
        self.phase = "idle"
        self.spec: PushSpec | None = None
        self.push_id = 0
        self.push_t_s = 0.0
        self._stop_t_s = 0.0
        self._stop_from: tuple[Vec, Vec] = (np.zeros(3), np.zeros(3))
        self._last_ref: tuple[Vec, Vec] = (np.zeros(3), np.zeros(3))
        self._error = False

    @property
    def busy(self) -> bool:
        """A push is running or the robot has not come to rest yet."""
        return self.phase in ("pushing", "stopping") or not self.at_rest

    @property
    def at_rest(self) -> bool:
        return self.limiter.at_rest and self.yaw.at_rest

    def start_push(self, spec: PushSpec, push_id: int) -> None:
        if self.busy:
            raise RuntimeError("a push is running")
        self.spec, self.push_id, self.push_t_s, self.phase = spec, push_id, 0.0, "pushing"

    def stop(self) -> None:
        """Ramp everything out smoothly (SIGINT/SIGTERM, abort)."""
        if self.phase == "stopping":
            return
        if self.phase != "pushing" and self.at_rest:
            return  # nothing is moving: nothing to ramp out
        self._stop_from = self._last_ref
        self._stop_t_s = 0.0
        self.phase = "stopping"

    def set_error(self) -> None:
        """The backend reports an error: ramp out like a stop, then stay in ``error``."""
        self._error = True
        self.stop()
        if self.phase != "stopping":
            self.phase = "error"

    def step(self, orientation_xyzw: Vec, now_ns: int) -> MotionOutput:
        dt = self.dt_s
        ref_lin, ref_ang = np.zeros(3), np.zeros(3)
        yaw_target = 0.0
        if self.phase == "pushing" and self.spec is not None:
            self.push_t_s = min(self.push_t_s + dt, self.spec.duration_s)
            ref_lin, ref_ang = reference_twist(self.spec, self.push_t_s)
            yaw_target = self.watchdog.target(now_ns)
            if self.push_t_s >= self.spec.duration_s:
                yaw_target = 0.0  # the push is over: the correction has nothing left to correct
        elif self.phase == "stopping":
            self._stop_t_s += dt
            u = min(1.0, self._stop_t_s / self.stop_time_s)
            # Smoothstep ramp from the reference velocity at the stop to zero: continuous
            # velocity and acceleration at both ends, so the limiter only has to follow.
            k = 1.0 - (6 * u**5 - 15 * u**4 + 10 * u**3)
            ref_lin, ref_ang = self._stop_from[0] * k, self._stop_from[1] * k
        else:
            self.watchdog.target(now_ns)  # keep expiring old commands while idle
        self._last_ref = (ref_lin, ref_ang)
        w = float(self.yaw.update(np.array([yaw_target]), dt)[0])
        lin = ref_lin + pivot_velocity(w, orientation_xyzw, self.watchdog.pivot)
        ang = ref_ang + w * _Z
        out_lin, out_ang = self.limiter.update(lin, ang, dt)
        if self.phase == "pushing" and self.spec is not None:
            if self.push_t_s >= self.spec.duration_s and self.at_rest:
                self.phase = "done"
        elif self.phase == "stopping" and self._stop_t_s >= self.stop_time_s and self.at_rest:
            self.phase = "error" if self._error else "done"
        return MotionOutput(out_lin, out_ang, float(out_ang[2]) if math.isfinite(out_ang[2]) else 0.0,
                            self.phase, self.push_t_s)
