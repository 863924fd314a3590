"""Motion generator: limits under any command stream, watchdog, push profile ends, pivoting."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.messages import PushSpec, YawCommand
from workstation.bridge.limits import (
    PANDA_LINEAR_ACCELERATION_M_S2,
    PANDA_LINEAR_JERK_M_S3,
    PANDA_LINEAR_VELOCITY_M_S,
    JerkLimitedTracker,
    Limits,
)
from workstation.bridge.motion import (
    MotionGenerator,
    check_push,
    pivot_velocity,
    planned_poses,
    reference_peaks,
    reference_twist,
    unit_profile,
)
from workstation.bridge.watchdog import CommandWatchdog
from workstation.geometry import (
    FINGER_LENGTH_M,
    euler_zyx_to_quat,
    integrate_pose,
    point_on_axis,
    quat_to_matrix,
)

DT = 0.001
TOL = 1 + 1e-9  # float rounding on the limits themselves
MS = 1_000_000


class Recorder:
    """Finite-difference velocity, acceleration and jerk norms of an emitted twist stream."""

    def __init__(self) -> None:
        self.v = [np.zeros(6)]
        self.a = [np.zeros(6)]
        self.max = {k: 0.0 for k in ("lv", "la", "lj", "av", "aa", "aj", "yaw", "yaw_a")}

    def add(self, lin: np.ndarray, ang: np.ndarray) -> None:
        v = np.concatenate([lin, ang])
        a = (v - self.v[-1]) / DT
        j = (a - self.a[-1]) / DT
        for key, val in (("lv", v[:3]), ("la", a[:3]), ("lj", j[:3]), ("av", v[3:]), ("aa", a[3:]),
                         ("aj", j[3:])):
            self.max[key] = max(self.max[key], float(np.linalg.norm(val)))
        self.max["yaw"] = max(self.max["yaw"], abs(float(v[5])))
        self.max["yaw_a"] = max(self.max["yaw_a"], abs(float(a[5])))
        self.v.append(v)
        self.a.append(a)

    def assert_within(self, limits: Limits) -> None:
        m = self.max
        assert np.all(np.isfinite(np.array(self.v)))
        assert m["lv"] <= limits.linear_velocity_m_s * TOL, m
        assert m["la"] <= limits.linear_acceleration_m_s2 * TOL, m
        assert m["lj"] <= limits.linear_jerk_m_s3 * TOL, m
        assert m["av"] <= limits.angular_velocity_rad_s * TOL, m
        assert m["aa"] <= limits.angular_acceleration_rad_s2 * TOL, m
        assert m["aj"] <= limits.angular_jerk_rad_s3 * TOL, m


def make(limits: Limits | None = None) -> tuple[MotionGenerator, CommandWatchdog]:
    lim = limits or Limits()
    wd = CommandWatchdog("panda0", lim.yaw_rate_rad_s, lim.absurd_yaw_rate_rad_s)
    return MotionGenerator(lim, wd, DT), wd


def yaw_cmd(rate: float, stamp_ns: int, valid_ms: float = 100.0, pivot: float = 0.5,
            seq: int = 0) -> YawCommand:
    return YawCommand(robot_id="panda0", seq=seq, stamp_wall_ns=stamp_ns, yaw_rate_rad_s=rate, pivot=pivot,
                      valid_for_ms=valid_ms, frame_seq=seq, frame_capture_wall_ns=0)


wild = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1e9, -1e9, float("nan"), float("inf"), 2.0, -2.0, 1e-12]),
    st.floats(-5.0, 5.0),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(targets=st.lists(st.tuples(st.lists(wild, min_size=3, max_size=3), st.integers(1, 40)),
                        min_size=1, max_size=25))
def test_tracker_never_exceeds_panda_limits(targets: list[tuple[list[float], int]]) -> None:
    lin = JerkLimitedTracker(PANDA_LINEAR_VELOCITY_M_S, PANDA_LINEAR_ACCELERATION_M_S2,
                             PANDA_LINEAR_JERK_M_S3)
    rec = Recorder()
    for target, hold in targets:
        for _ in range(hold):
            rec.add(lin.update(np.array(target), DT), np.zeros(3))
    for _ in range(600):  # and it comes back to rest within the limits too
        rec.add(lin.update(np.zeros(3), DT), np.zeros(3))
    rec.assert_within(Limits())
    assert lin.at_rest


def test_tracker_settles_exactly_without_chatter() -> None:
    tr = JerkLimitedTracker(1.7, 13.0, 6500.0)
    for _ in range(400):
        v = tr.update(np.array([0.1, -0.05, 0.02]), DT)
    np.testing.assert_array_equal(v, [0.1, -0.05, 0.02])
    np.testing.assert_array_equal(tr.a, np.zeros(3))


push_specs = st.one_of(
    st.builds(PushSpec, trajectory=st.just("linear"), distance_m=st.floats(0.005, 0.2),
              duration_s=st.floats(0.5, 4.0), direction=st.sampled_from([-1, 1])),
    st.builds(PushSpec, trajectory=st.just("circular"), distance_m=st.floats(0.005, 0.2),
              duration_s=st.floats(0.5, 4.0), direction=st.sampled_from([-1, 1]),
              rise_m=st.floats(-0.1, 0.1), roll_rad=st.floats(-0.8, 0.8)),
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=push_specs,
       commands=st.lists(st.tuples(wild, st.one_of(st.floats(-50, 300), st.just(0.0), st.just(-1.0)),
                                   st.floats(0, 1), st.integers(1, 60)), max_size=30),
       yaw0=st.floats(-0.9, 0.9))
def test_generator_limits_under_random_command_streams(spec: PushSpec,
                                                       commands: list[tuple[float, float, float, int]],
                                                       yaw0: float) -> None:
    limits = Limits()
    mg, wd = make(limits)
    mg.start_push(spec, 1)
    q = euler_zyx_to_quat(yaw0, 0.0, 0.0)
    p = np.zeros(3)
    rec = Recorder()
    now = 0
    seq = 0
    for rate, valid, pivot, hold in commands:
        if math.isfinite(valid):
            wd.submit(yaw_cmd(rate, now, valid, pivot, seq), now)
        seq += 1
        for _ in range(hold):
            out = mg.step(q, now)
            rec.add(out.linear_m_s, out.angular_rad_s)
            p, q = integrate_pose(p, q, out.linear_m_s, out.angular_rad_s, DT)
            now += MS
    for _ in range(int(spec.duration_s / DT) + 1500):
        out = mg.step(q, now)
        rec.add(out.linear_m_s, out.angular_rad_s)
        p, q = integrate_pose(p, q, out.linear_m_s, out.angular_rad_s, DT)
        now += MS
        if out.phase == "done":
            break
    rec.assert_within(limits)
    assert rec.max["yaw"] <= limits.yaw_rate_rad_s * TOL + 1e-9
    assert mg.phase == "done" and mg.at_rest


def test_absurd_and_nonfinite_commands_are_rejected_and_stop_the_yaw() -> None:
    mg, wd = make()
    mg.start_push(PushSpec("linear", 0.05, 3.0, 1), 1)
    q = np.array([0.0, 0.0, 0.0, 1.0])
    now = 0
    assert wd.submit(yaw_cmd(0.5, now, 1000.0), now) == ""
    for _ in range(300):
        out = mg.step(q, now)
        now += MS
    assert out.yaw_rate_rad_s == pytest.approx(0.5)
    for bad in (float("nan"), 1e9, float("-inf")):
        assert wd.submit(yaw_cmd(bad, now, 1000.0, seq=1), now) != ""
    assert wd.submit(yaw_cmd(0.5, now, float("nan"), seq=1), now) != ""  # non-finite validity
    for _ in range(300):
        out = mg.step(q, now)
        now += MS
    assert out.yaw_rate_rad_s == 0.0
    assert wd.stats.rejected == 4
    # A merely large finite command is clamped to the yaw limit, not rejected.
    assert wd.submit(yaw_cmd(50.0, now, 1000.0, seq=2), now) == ""
    for _ in range(400):
        out = mg.step(q, now)
        now += MS
    assert out.yaw_rate_rad_s == pytest.approx(mg.limits.yaw_rate_rad_s)


def test_watchdog_decays_an_expired_command_to_zero_within_the_limits() -> None:
    limits = Limits()
    mg, wd = make(limits)
    mg.start_push(PushSpec("linear", 0.05, 5.0, 1), 1)
    q = np.array([0.0, 0.0, 0.0, 1.0])
    wd.submit(yaw_cmd(0.8, 0, valid_ms=200.0), 0)
    yaws = []
    for k in range(800):
        yaws.append(mg.step(q, k * MS).yaw_rate_rad_s)
    yaw = np.array(yaws)
    assert yaw[190] == pytest.approx(0.8)  # held while valid
    # After expiry at 200 ms: non-increasing, zero within the time-optimal v/a + a/j plus 10 ms.
    decay = yaw[200:]
    assert np.all(np.diff(decay) <= 1e-12)
    t_bound = 0.8 / limits.yaw_acceleration_rad_s2 + limits.yaw_acceleration_rad_s2 / limits.yaw_jerk_rad_s3
    assert np.all(decay[int(t_bound / DT) + 10:] == 0.0)
    acc = np.abs(np.diff(yaw)) / DT
    assert acc.max() <= limits.yaw_acceleration_rad_s2 * TOL
    assert wd.stats.expired == 1


@pytest.mark.parametrize("valid_ms", [0.0, -5.0])
def test_command_without_validity_is_never_applied(valid_ms: float) -> None:
    mg, wd = make()
    mg.start_push(PushSpec("linear", 0.05, 2.0, 1), 1)
    q = np.array([0.0, 0.0, 0.0, 1.0])
    wd.submit(yaw_cmd(0.5, 0, valid_ms=valid_ms), 0)
    assert all(mg.step(q, k * MS).yaw_rate_rad_s == 0.0 for k in range(200))


def test_yaw_is_not_applied_when_no_push_runs() -> None:
    mg, wd = make()
    q = np.array([0.0, 0.0, 0.0, 1.0])
    wd.submit(yaw_cmd(0.5, 0, valid_ms=1000.0), 0)
    outs = [mg.step(q, k * MS) for k in range(200)]
    assert all(not np.any(o.linear_m_s) and not np.any(o.angular_rad_s) for o in outs)


def test_unit_profile_starts_and_ends_at_rest_and_reaches_one() -> None:
    for u in (0.0, 1.0):
        _, v, a, _ = unit_profile(u)
        assert v == 0.0 and a == 0.0
    assert unit_profile(1.0 - 1e-12)[0] == pytest.approx(1.0, abs=1e-9)
    assert unit_profile(1e-9)[1] == pytest.approx(0.0, abs=1e-9)
    assert unit_profile(1 - 1e-9)[2] == pytest.approx(0.0, abs=1e-6)
    # Numerical derivative matches the analytic velocity (profile is self-consistent).
    for u in np.linspace(0.01, 0.99, 23):
        h = 1e-6
        assert (unit_profile(u + h)[0] - unit_profile(u - h)[0]) / (2 * h) == pytest.approx(
            unit_profile(u)[1], rel=1e-4, abs=1e-6)


@pytest.mark.parametrize("spec", [
    PushSpec("linear", 0.05, 2.0, 1),
    PushSpec("linear", 0.12, 1.0, -1),
    PushSpec("circular", 0.08, 3.0, -1, rise_m=0.04, roll_rad=math.pi / 4),
])
def test_every_push_starts_and_ends_at_zero_velocity_and_acceleration(spec: PushSpec) -> None:
    mg, _ = make()
    q0 = euler_zyx_to_quat(0.3, 0.0, 0.0)
    p, q = np.zeros(3), q0.copy()
    rec = Recorder()
    mg.start_push(spec, 1)
    out = None
    for k in range(int(spec.duration_s / DT) + 500):
        out = mg.step(q, k * MS)
        rec.add(out.linear_m_s, out.angular_rad_s)
        p, q = integrate_pose(p, q, out.linear_m_s, out.angular_rad_s, DT)
        if out.phase == "done":
            break
    assert out is not None and out.phase == "done"
    v, a = np.array(rec.v), np.array(rec.a)
    # Start: from rest, and the first emitted step is tiny (jerk-limited onset).
    assert np.linalg.norm(v[1]) < 1e-4 and np.linalg.norm(a[1]) < 0.1
    # End: exactly at rest.
    assert not np.any(v[-1]) and not np.any(mg.limiter.linear.a) and not np.any(mg.limiter.angular.a)
    # Reached the planned end pose (the limiter followed the reference).
    pos_plan, q_plan = planned_poses(np.zeros(3), q0, spec, 0.0, [spec.duration_s])
    np.testing.assert_allclose(p, pos_plan[0], atol=2e-5)
    assert abs(abs(float(np.dot(q, q_plan[0]))) - 1.0) < 1e-8
    rec.assert_within(Limits())


def test_planned_poses_match_the_executed_reference() -> None:
    spec = PushSpec("circular", 0.06, 2.0, 1, rise_m=0.03, roll_rad=0.5)
    mg, _ = make()
    p, q = np.array([0.4, 0.1, 0.3]), euler_zyx_to_quat(0.2, 0.0, 0.0)
    mg.start_push(spec, 1)
    traj = []
    for k in range(int(spec.duration_s / DT) + 10):
        out = mg.step(q, k * MS)
        p, q = integrate_pose(p, q, out.linear_m_s, out.angular_rad_s, DT)
        traj.append((mg.push_t_s, p.copy(), q.copy()))
    t_now, p_now, q_now = traj[499]  # plan from half a second in
    offsets = [0.0, 0.1, 0.5, 1.0, 5.0]
    pos, quats = planned_poses(p_now, q_now, spec, t_now, offsets)
    np.testing.assert_allclose(pos[0], p_now, atol=1e-12)
    for off, pp, qq in zip(offsets, pos, quats, strict=True):
        idx = min(499 + round(off / DT), len(traj) - 1)
        np.testing.assert_allclose(pp, traj[idx][1], atol=3e-5)
        assert abs(abs(float(np.dot(qq, traj[idx][2]))) - 1.0) < 1e-7
    np.testing.assert_allclose(pos[-1], pos[-2] if offsets[-2] + t_now >= spec.duration_s else pos[-1])


@settings(max_examples=50, deadline=None)
@given(yaw=st.floats(-math.pi, math.pi), pitch=st.floats(-0.5, 0.5), roll=st.floats(-0.8, 0.8),
       s=st.floats(0.0, 1.0), w=st.floats(-1.0, 1.0))
def test_pivot_point_stays_still_to_first_order(yaw: float, pitch: float, roll: float, s: float,
                                                 w: float) -> None:
    q = euler_zyx_to_quat(yaw, pitch, roll)
    p = np.array([0.5, 0.0, 0.3])
    lin = pivot_velocity(w, q, s)
    ang = np.array([0.0, 0.0, w])
    # Velocity of the pivot point of the rigid body is zero exactly ...
    r = quat_to_matrix(q) @ point_on_axis(s)
    np.testing.assert_allclose(lin + np.cross(ang, r), 0.0, atol=1e-15)
    # ... so over one period it moves O(dt^2) while the tip moves O(dt).
    p1, q1 = integrate_pose(p, q, lin, ang, DT)
    pivot0 = p + r
    pivot1 = p1 + quat_to_matrix(q1) @ point_on_axis(s)
    assert np.linalg.norm(pivot1 - pivot0) <= abs(w) ** 2 * FINGER_LENGTH_M * DT**2 + 1e-15
    tip0 = p + quat_to_matrix(q) @ point_on_axis(1.0)
    tip1 = p1 + quat_to_matrix(q1) @ point_on_axis(1.0)
    if abs(w) > 0.1 and s < 0.5:
        assert np.linalg.norm(tip1 - tip0) > 100 * np.linalg.norm(pivot1 - pivot0)


def test_generator_turns_about_the_pivot_while_pushing() -> None:
    """With a yaw command in force the pivot moves with the reference only (to first order)."""
    spec = PushSpec("linear", 0.05, 2.0, 1)
    mg, wd = make()
    q = euler_zyx_to_quat(0.35, 0.0, 0.0)
    p = np.zeros(3)
    mg.start_push(spec, 1)
    wd.submit(yaw_cmd(0.6, 0, valid_ms=5000.0, pivot=0.8), 0)
    for k in range(1500):
        out = mg.step(q, k * MS)
        r = quat_to_matrix(q) @ point_on_axis(0.8)
        pivot_v = out.linear_m_s + np.cross(out.angular_rad_s, r)
        ref_lin, _ = reference_twist(spec, mg.push_t_s)
        np.testing.assert_allclose(pivot_v, ref_lin, atol=1e-9)
        p, q = integrate_pose(p, q, out.linear_m_s, out.angular_rad_s, DT)
    assert out.yaw_rate_rad_s == pytest.approx(0.6)


def test_push_checks_reject_references_beyond_the_limits() -> None:
    limits = Limits()
    assert check_push(PushSpec("linear", 0.05, 2.0, 1), limits) == ""
    too_fast = PushSpec("linear", 1.0, 0.05, 1)
    assert reference_peaks(too_fast)[0] > limits.push_speed_m_s
    assert "peak speed" in check_push(too_fast, limits)
    twisty = PushSpec("circular", 0.01, 0.3, 1, rise_m=0.0, roll_rad=1.5)
    assert "angular" in check_push(twisty, limits)


def test_limits_refuse_values_above_the_panda() -> None:
    with pytest.raises(ValueError, match="linear_velocity_m_s"):
        Limits(linear_velocity_m_s=2.0)
    with pytest.raises(ValueError, match="yaw_rate_rad_s"):
        Limits(yaw_rate_rad_s=float("nan"))
    with pytest.raises(ValueError, match="absurd"):
        Limits(absurd_yaw_rate_rad_s=0.1)


def test_a_robot_error_mid_push_ramps_out_within_the_limits_and_latches() -> None:
    mg, _ = make()
    q = np.array([0.0, 0.0, 0.0, 1.0])
    rec = Recorder()
    mg.start_push(PushSpec("linear", 0.1, 2.0, 1), 1)
    for k in range(1000):
        out = mg.step(q, k * MS)
        rec.add(out.linear_m_s, out.angular_rad_s)
    assert np.linalg.norm(out.linear_m_s) > 0.05
    mg.set_error()
    phases = set()
    for k in range(1000, 1600):
        out = mg.step(q, k * MS)
        rec.add(out.linear_m_s, out.angular_rad_s)
        phases.add(out.phase)
    assert phases == {"stopping", "error"} and out.phase == "error" and mg.at_rest
    speeds = np.linalg.norm(np.array(rec.v)[1001:, :3], axis=1)
    assert np.all(np.diff(speeds) <= 1e-12)  # a ramp, not a jolt
    rec.assert_within(Limits())
