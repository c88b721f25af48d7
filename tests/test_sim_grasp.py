"""A static grasp in the sim, by contact physics only: the fingers close on the flange
with bounded force and the object is lifted off its support (no attachment)."""

from __future__ import annotations

import numpy as np
import pytest

from models import grasp_object, hand
from models.params import HAND
from models.robot import Robot
from services.sim.core import SimConfig, SimCore
from services.sim.sdh2 import MAX_TORQUE

# Hand pointing straight down above the object region (found by a grid search; G at
# about (0.597, 0, 0.333) m).
Q_GRASP = np.deg2rad([0.0, 25.0, 0.0, -65.0, 0.0, 90.0, 90.0])
# joint PD gains scaled to the link inertias (joint 7 carries only ~0.03 kg m^2, so a
# uniform damping gain would make the explicit 1 ms loop unstable there)
KP = np.array([600.0, 600.0, 300.0, 300.0, 60.0, 40.0, 10.0])  # [N m/rad]
KD = np.array([50.0, 50.0, 25.0, 25.0, 5.0, 3.0, 0.8])  # [N m s/rad]


def _object_pose_for_hand(robot: Robot, q: np.ndarray, q_h: np.ndarray) -> np.ndarray:
    """H_0^o that puts the object's grasp point g at the hand's G with R_0^g = R_0^h (4.10a)."""
    H_h = robot.fk(q, "hand")
    p_G = H_h[:3, :3] @ hand.finger_points(q_h)["G"] + H_h[:3, 3]
    R_o = H_h[:3, :3] @ grasp_object.rotation_object_to_grasp(0.0).T
    H = np.eye(4)
    H[:3, :3] = R_o
    H[:3, 3] = p_G - R_o @ grasp_object.GRASP_POINT_OBJECT
    return H


def _hold(core: SimCore, robot: Robot, q_ref: np.ndarray, steps: int,
          finger_cmd: np.ndarray | None = None) -> None:
    for k in range(steps):
        s = core.arm_state()
        tau = robot.gravity(s.q) + KP * (q_ref - s.q) - KD * s.qd
        core.command_torque(tau, core.step_index)
        if finger_cmd is not None and k % 20 == 0:
            core.command_fingers(finger_cmd)
        core.step()


@pytest.fixture(scope="module")
def grasped():
    robot = Robot()
    core = SimCore(SimConfig())
    H_obj = _object_pose_for_hand(robot, Q_GRASP, np.asarray(HAND.q_h0))
    core.reset(Q_GRASP, H_obj)
    _hold(core, robot, Q_GRASP, 200)
    closing = np.array([0.0, 0.6, 0.0, 0.0, 0.0, 0.6, 0.0])  # [rad/s] proximal joints
    _hold(core, robot, Q_GRASP, 1500, closing)
    at_close = core.truth()
    # lift the hand by 8 cm: joint step from the position Jacobian's pseudo-inverse
    J = robot.jacobian(Q_GRASP, "hand")[:3]
    q_lift = Q_GRASP + np.linalg.pinv(J) @ np.array([0.0, 0.0, 0.08])
    for alpha in np.linspace(0.0, 1.0, 20):
        _hold(core, robot, Q_GRASP + alpha * (q_lift - Q_GRASP), 100, closing)
    _hold(core, robot, q_lift, 500, closing)
    yield core, H_obj, at_close, core.truth()
    core.close()


def test_fingers_close_on_the_flange_with_bounded_force(grasped) -> None:
    _, H_obj, at_close, _ = grasped
    links = {c.link for c in at_close.contacts}
    assert {"sdh2_finger_1_distal_link", "sdh2_finger_3_distal_link"} <= links
    total = sum(c.normal_force for c in at_close.contacts)
    assert total > 1.0  # the object is squeezed
    # bounded: the motors' torque bound over the shortest lever (the distal link length)
    bound = 2 * (MAX_TORQUE[1] + MAX_TORQUE[2]) / HAND.h_T1
    assert total < bound
    # closing did not shove the object around: it still sits where it was placed
    assert np.linalg.norm(at_close.transform_object_to_base[:3, 3] - H_obj[:3, 3]) < 5e-3


def test_object_is_lifted_off_its_support(grasped) -> None:
    _, H_obj, _, lifted = grasped
    rise = lifted.transform_object_to_base[2, 3] - H_obj[2, 3]
    assert rise > 0.05
    assert not lifted.object_on_support
    assert lifted.contacts
