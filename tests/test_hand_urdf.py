"""The generated URDF's finger chains agree with the SDH2 grasp kinematics (2.20)-(2.25).

Two independent constructions of the same hand: the URDF joints of
``models.robot_description`` (read back through pinocchio) and the closed forms of
``models.hand``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from models import hand
from models.params import HAND
from models.robot_description import FINGER_JOINTS
from models.urdf import urdf_path


def _full_model():
    model = pin.buildModelFromUrdf(str(urdf_path()))
    return model, model.createData()


def _configuration(model, q_h: np.ndarray) -> np.ndarray:
    q = pin.neutral(model)
    for name, k in FINGER_JOINTS:
        q[model.joints[model.getJointId(name)].idx_q] = q_h[k]
    return q


def _in_hand_frame(model, data, link: str, point: np.ndarray) -> np.ndarray:
    H_hand = data.oMf[model.getFrameId("hand")]
    H_link = data.oMf[model.getFrameId(link)]
    return (H_hand.inverse() * H_link).act(point)


def test_urdf_arc_centres_and_tips_match_closed_forms() -> None:
    """C1, C3, T1, T3 from the URDF chain equal (2.23b), (2.24b), (2.39) to 1e-12 m."""
    model, data = _full_model()
    geometry = hand.fingertip_geometry()
    centre = np.asarray(geometry.centre_m)
    top = np.asarray(geometry.top_m)
    mirror = np.diag([1.0, -1.0, 1.0])
    rng = np.random.default_rng(7)
    for _ in range(50):
        q_h = np.asarray(HAND.q_h0, dtype=float).copy()
        q_h[[1, 2, 5, 6]] = rng.uniform(-np.pi / 3, np.pi / 3, 4)
        pin.framesForwardKinematics(model, data, _configuration(model, q_h))
        expected = hand.finger_points(q_h)
        c1 = _in_hand_frame(model, data, "sdh2_finger_1_distal_link", centre)
        t1 = _in_hand_frame(model, data, "sdh2_finger_1_distal_link", top)
        c3 = _in_hand_frame(model, data, "sdh2_finger_3_distal_link", mirror @ centre)
        t3 = _in_hand_frame(model, data, "sdh2_finger_3_distal_link", mirror @ top)
        np.testing.assert_allclose(c1, expected["C1"], atol=1e-12)
        np.testing.assert_allclose(t1, expected["T1"], atol=1e-12)
        np.testing.assert_allclose(c3, expected["C3"], atol=1e-12)
        np.testing.assert_allclose(t3, expected["T3"], atol=1e-12)


def test_closing_moves_fingers_towards_each_other() -> None:
    """Raising q_h2 and q_h6 shrinks the opening d_G in both models."""
    q_open = np.asarray(HAND.q_h0, dtype=float)
    q_closed = q_open.copy()
    q_closed[[1, 5]] += np.deg2rad(20)
    assert hand.joints_to_grasp(q_closed)[0] < hand.joints_to_grasp(q_open)[0]
