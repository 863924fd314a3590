"""franky backend against franky's real motion classes, with only franky.Robot faked."""

from __future__ import annotations

import threading
from typing import Any

import franky
import numpy as np
import pytest

from protocol import keys
from protocol.messages import PushReply, PushRequest, PushSpec
from protocol.transport import ZenohSettings, alive_keys, loopback_settings, open_session, query
from tests.conftest import free_port
from tests.waiting import wait_until
from workstation.bridge.franky_backend import FrankyBackend, FrankyConfig
from workstation.bridge.franky_fake import FakeFrankyRobot, FakeRobotViolation
from workstation.bridge.limits import Limits
from workstation.bridge.motion import MotionGenerator, planned_poses
from workstation.bridge.pacing import DeadlineScheduler
from workstation.bridge.process import Bridge, BridgeConfig
from workstation.bridge.watchdog import CommandWatchdog
from workstation.geometry import quat_to_matrix

# A finger mounted along the flange's Z, 12 cm out: F's +X is the EE's +Z.
MOUNT = FrankyConfig(fci_hostname="172.16.0.2", ee_to_finger_translation_m=(0.0, 0.0, 0.12),
                     ee_to_finger_xyzw=(0.0, -0.7071067811865476, 0.0, 0.7071067811865476))
START_EE = np.array([[1.0, 0, 0, 0.4], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.45], [0, 0, 0, 1.0]])


def backend_with_fake(config: FrankyConfig = MOUNT) -> tuple[FrankyBackend, list[FakeFrankyRobot]]:
    made: list[FakeFrankyRobot] = []

    def factory(host: str, **kwargs: Any) -> FakeFrankyRobot:
        robot = FakeFrankyRobot(host, start_ee_matrix=START_EE, **kwargs)
        made.append(robot)
        return robot

    return FrankyBackend(config, robot_factory=factory), made


def test_connect_uses_franky_types_and_reports_the_finger_frame_pose() -> None:
    backend, made = backend_with_fake()
    backend.connect()
    robot = made[0]
    assert robot.fci_hostname == "172.16.0.2"
    pose = backend.pose()
    # F = EE * EE_T_F: the finger origin is 12 cm along the EE's Z (pointing down here).
    np.testing.assert_allclose(pose.position, (0.4, 0.0, 0.45 - 0.12), atol=1e-9)
    r = quat_to_matrix(pose.orientation_xyzw)
    np.testing.assert_allclose(r[:, 0], START_EE[:3, 2], atol=1e-7)  # F's axis = EE's Z
    backend.disconnect()
    assert not backend.is_connected


def test_a_push_becomes_preempting_async_velocity_motions_that_follow_the_plan() -> None:
    backend, made = backend_with_fake()
    backend.connect()
    robot = made[0]
    robot.expected_ee_frame = np.asarray(franky.Affine(np.array(MOUNT.ee_to_finger_translation_m),
                                                       np.array(MOUNT.ee_to_finger_xyzw)).matrix)
    limits = Limits()
    mg = MotionGenerator(limits, CommandWatchdog("panda0", 1.0, 100.0), 1e-3)
    spec = PushSpec("circular", 0.02, 0.4, 1, rise_m=0.01, roll_rad=0.3)
    p0, q0 = backend.pose().as_arrays()
    mg.start_push(spec, 1)
    sched = DeadlineScheduler(1_000_000)
    for _ in range(2000):
        out = mg.step(backend.pose().as_arrays()[1], 0)
        backend.apply_twist(out.linear_m_s, out.angular_rad_s, 1e-3)
        backend.step(1e-3)
        if out.phase == "done":
            break
        sched.wait()
    assert out.phase == "done"
    end_p, end_q = backend.pose().as_arrays()
    backend.disconnect()
    assert robot.violations == []
    kinds = [c.kind for c in robot.calls]
    assert kinds.count("velocity") >= 10 and kinds[-1] in ("velocity", "stop")
    assert all(c.asynchronous for c in robot.calls if c.kind == "velocity")
    assert all(c.duration_ms == MOUNT.hold_ms for c in robot.calls if c.kind == "velocity")
    # Decimated to the command period, not one franky motion per 1 ms cycle.
    assert len(robot.calls) < 0.5 * spec.duration_s * 1000
    # The last velocity motion commands rest.
    last = [c for c in robot.calls if c.kind == "velocity"][-1]
    assert last.linear_m_s == (0.0, 0.0, 0.0) and last.angular_rad_s == (0.0, 0.0, 0.0)
    # F (not the flange) moved along base Y and Z and turned about base X as planned. The fake
    # integrates on the wall clock, so a loaded machine stretches each motion by up to hold_ms:
    # the check is on directions and frames, with a generous tolerance on magnitudes.
    plan_p, _ = planned_poses(p0, q0, spec, 0.0, [spec.duration_s])
    moved, planned = end_p - p0, plan_p[0] - p0
    assert abs(moved[0]) < 1e-6
    np.testing.assert_allclose(moved[1:], planned[1:], rtol=0.35)
    turn = 2 * np.arccos(min(1.0, abs(float(np.dot(end_q, q0)))))
    assert turn == pytest.approx(spec.roll_rad, rel=0.35)
    rel = quat_to_matrix(end_q) @ quat_to_matrix(q0).T  # rotation between start and end, base frame
    axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    assert abs(axis[0]) > 0.99 * np.linalg.norm(axis)  # about base X


def test_the_fake_refuses_what_the_robot_would_refuse() -> None:
    backend, made = backend_with_fake()
    backend.connect()
    robot = made[0]
    # A twist above the Panda's limit (bypassing the bridge's limiter) is caught ...
    backend.apply_twist(np.array([0.0, 2.0, 0.0]), np.zeros(3), 1e-3)
    assert "limit" in robot.violations[-1]
    assert backend.error().startswith("franky move failed")
    # ... and so is a change of control type or a blocking velocity motion.
    with pytest.raises(FakeRobotViolation, match="Cartesian velocity"):
        robot.move(franky.CartesianMotion(franky.Affine(np.zeros(3))), asynchronous=True)
    with pytest.raises(FakeRobotViolation, match="asynchronous"):
        robot.move(franky.CartesianVelocityMotion(franky.Twist(np.zeros(3), np.zeros(3))), asynchronous=False)


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="relative_dynamics_factor"):
        FrankyConfig(fci_hostname="x", relative_dynamics_factor=1.5)
    with pytest.raises(ValueError, match="command_period_ms"):
        FrankyConfig(fci_hostname="x", hold_ms=5, command_period_ms=10.0)
    with pytest.raises(ValueError, match="fci_hostname"):
        FrankyBackend(FrankyConfig()).connect()


def test_a_robot_in_error_rejects_pushes_over_zenoh() -> None:
    backend, made = backend_with_fake()
    port = free_port()
    bridge = Bridge(backend, BridgeConfig(), Limits(), loopback_settings(port))
    thread = threading.Thread(target=bridge.run)
    thread.start()
    try:
        client = ZenohSettings(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",))
        with open_session(client) as session:
            wait_until(lambda: bool(made), 10.0, "the backend to connect")
            wait_until(lambda: bool(alive_keys(session, keys.robot_alive("panda0"), timeout_s=0.5)), 10.0,
                       "the bridge to be reachable")
            ok = query(session, keys.robot_push("panda0"),
                       PushRequest(spec=PushSpec("linear", 0.01, 0.3, 1), requested_by="test"),
                       expect=PushReply, timeout_s=3.0)
            assert ok.replies and ok.replies[0].accepted
            wait_until(lambda: bridge.motion.phase == "done", 10.0, "the push to finish")
            made[0].has_errors = True
            wait_until(lambda: bool(bridge.backend.error()), 5.0, "the error to be seen")

            def rejected() -> bool:
                r = query(session, keys.robot_push("panda0"),
                          PushRequest(spec=PushSpec("linear", 0.01, 0.3, 1), requested_by="test"),
                          expect=PushReply, timeout_s=3.0)
                return bool(r.replies) and r.replies[0].reason.startswith("robot in error")

            wait_until(rejected, 5.0, "a push to be rejected with 'robot in error'")
    finally:
        bridge.request_stop()
        thread.join(10.0)
    assert not thread.is_alive()
    assert made[0].violations == []


def test_disconnect_while_moving_sends_the_stop_motion() -> None:
    backend, made = backend_with_fake()
    backend.connect()
    backend.apply_twist(np.array([0.0, 0.05, 0.0]), np.zeros(3), 1e-3)
    backend.disconnect()
    robot = made[0]
    assert [c.kind for c in robot.calls] == ["velocity", "stop"]
    assert robot.violations == []
    # Used after disconnect: a typed error, not a call on a robot we let go of.
    from workstation.bridge.backend import NotConnectedError

    with pytest.raises(NotConnectedError):
        backend.pose()


def test_a_robot_that_cannot_be_reached_is_reported_not_raised(capsys: Any, monkeypatch: Any) -> None:
    from workstation.cli import main

    def unreachable(host: str, **kwargs: Any) -> None:
        raise franky.NetworkException(f"cannot reach {host}")  # what franky raises without a robot

    monkeypatch.setattr(franky, "Robot", unreachable)
    rc = main(["bridge", "--backend", "franky", "--fci-host", "172.16.0.99", "--connect",
               f"tcp/127.0.0.1:{free_port()}", "--listen", f"tcp/127.0.0.1:{free_port()}"])
    assert rc == 1
    assert "franky backend: cannot connect" in capsys.readouterr().err
