"""The yaw sign convention checked on the real simulated world (MuJoCo).

tests/test_sim_world.py establishes the physics: a positive yaw about the contact
holds the stem back from the tip in either push direction. The controllers'
geometric sign must agree, so a PD servo on the true stem location reduces the
stem's travel along the finger compared with open loop, for both directions.
"""

from __future__ import annotations

import numpy as np
import pytest

from workstation.control.config import ControllerConfig
from workstation.control.controllers import PD, ControlInput, OpenLoop, stem_shift_sign
from workstation.geometry import FINGER_LENGTH_M, quat_to_matrix
from workstation.sim.scene import SceneConfig
from workstation.sim.world import SimWorld

DT = 0.001
CONTROL_EVERY = 17  # ~60 Hz, like the camera


def stem_travel(direction: int, controller: OpenLoop | PD) -> float:
    world = SimWorld(SceneConfig(zone=3, seed=1, direction=direction), timestep_s=DT)
    cfg = world.scene
    speed = cfg.push_distance_m / cfg.push_duration_s
    s_ref: float | None = None
    action = 0.0
    s_seen: list[float] = []
    for k in range(round(cfg.push_duration_s / DT)):
        truth = world.truth()
        _, q = world.finger_pose()
        if k % CONTROL_EVERY == 0:
            if truth.in_contact and truth.s is not None and s_ref is None:
                s_ref = truth.s
            action = controller.step(ControlInput(k * DT, bool(truth.in_contact), truth.s, s_ref, None,
                                                  stem_shift_sign(q, direction))).action_rad_s
        lin = np.array([0.0, direction * speed, 0.0])
        ang = np.zeros(3)
        if truth.in_contact and truth.s is not None:
            s_seen.append(truth.s)
            ang[2] = action
            # turn about the contact line, as the bridge's motion generator does
            lin -= np.cross(ang, quat_to_matrix(q) @ np.array([truth.s * FINGER_LENGTH_M, 0.0, 0.0]))
        world.step(lin, ang)
    assert len(s_seen) > 200, "the finger hardly touched the stem"
    return max(s_seen) - min(s_seen)


@pytest.mark.parametrize("direction", [1, -1])
def test_pd_with_the_geometric_sign_holds_the_stem_in_the_sim(direction: int) -> None:
    open_loop = stem_travel(direction, OpenLoop(ControllerConfig(kind="open-loop")))
    pd = stem_travel(direction, PD(ControllerConfig(kind="pd")))
    assert open_loop > 0.1  # the push alone slides the stem towards the tip
    assert pd < 0.7 * open_loop, (pd, open_loop)
