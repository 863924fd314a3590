"""Shared rigid-body maths."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from workstation import geometry as g

angles = st.floats(-3.0, 3.0)


@given(angles, st.floats(-1.4, 1.4), angles)
def test_euler_round_trip(yaw: float, pitch: float, roll: float) -> None:
    q = g.euler_zyx_to_quat(yaw, pitch, roll)
    assert np.allclose(g.quat_to_euler_zyx(q), [yaw, pitch, roll], atol=1e-7)
    assert np.allclose(g.quat_to_matrix(q) @ g.quat_to_matrix(q).T, np.eye(3), atol=1e-9)


def test_integrate_pose_rotates_about_base_z() -> None:
    p, q = g.integrate_pose([0, 0, 0], [0, 0, 0, 1], [0.1, 0, 0], [0, 0, math.pi], 0.5)
    assert np.allclose(p, [0.05, 0, 0])
    assert np.allclose(g.quat_to_euler_zyx(q), [math.pi / 2, 0, 0])


def test_slerp_midpoint() -> None:
    q0 = g.euler_zyx_to_quat(0, 0, 0)
    q1 = g.euler_zyx_to_quat(1.0, 0, 0)
    assert np.allclose(g.quat_to_euler_zyx(g.slerp(q0, q1, 0.5)), [0.5, 0, 0])
    assert np.allclose(g.slerp(q0, q1, 0.0), q0) and np.allclose(g.slerp(q0, q1, 1.0), q1)
