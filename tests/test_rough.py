"""Rough poses (issue 14): the support-plane choice of services.estimator.rough, vision's
"rough" measurement of a single far marker in a render, and the estimator node that
publishes it flagged rough and invalid, never as a filter estimate."""

from __future__ import annotations

import numpy as np
import pytest

from common.bus import MemoryNetwork
from common.convert import matrix_from_pose, pose_from_matrix
from models import grasp_object as obj
from models.params import CAMERA, HAND, SCENARIO
from models.robot import Robot
from models.rotations import rot_x
from schemas import topics
from schemas.perception import CameraPoseMeasurement
from schemas.robot import JointState
from services.estimator.ekf import FilterConfig, ObjectPoseFilter
from services.estimator.node import EstimatorNode, NodeConfig
from services.estimator.rough import MAX_TILT, rough_pose, tilt_from_vertical, upright
from services.sim.world import World
from services.vision.detector.pose import MarkerPoseEstimator
from services.vision.node import measurement_from_result


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0)))


def test_upright_keeps_yaw_and_position() -> None:
    """A pose tilted by 10 deg about a horizontal axis: upright puts y_o on the vertical,
    changes the rotation by exactly the tilt, keeps the position and the yaw."""
    H = obj.random_object_pose(7)
    tilted = H.copy()
    tilted[:3, :3] = rot_x(np.deg2rad(10.0)) @ H[:3, :3]
    assert tilt_from_vertical(tilted) == pytest.approx(np.deg2rad(10.0), abs=np.deg2rad(2.6))
    U = upright(tilted)
    assert tilt_from_vertical(U) < 1e-9
    np.testing.assert_array_equal(U[:3, 3], tilted[:3, 3])
    assert _angle(U[:3, :3], tilted[:3, :3]) == pytest.approx(tilt_from_vertical(tilted))
    exact = obj.transform_object_to_base(H[:3, 3], 0.0, 0.4, 0.0)  # upright, yaw 0.4
    np.testing.assert_allclose(upright(exact), exact, atol=1e-12)


def test_the_candidate_on_its_support_wins() -> None:
    """Of the true pose and its planar-ambiguity mirror (tilted 40 deg), the true one;
    both tilted beyond MAX_TILT: none."""
    H_ob = obj.random_object_pose(3)
    H0c = Robot().fk(np.asarray(SCENARIO.q0_a), "camera")
    H_co = np.linalg.solve(H0c, H_ob)
    mirror = H_ob.copy()
    mirror[:3, :3] = rot_x(np.deg2rad(40.0)) @ H_ob[:3, :3]
    got = rough_pose([np.linalg.solve(H0c, mirror), H_co], H0c)
    assert _angle(got[:3, :3], H_ob[:3, :3]) < np.deg2rad(3.6)  # (6.3): alpha, gamma 2.5 deg
    np.testing.assert_allclose(got[:3, 3], H_ob[:3, 3], atol=1e-12)
    far = H_ob.copy()
    far[:3, :3] = rot_x(np.pi / 2) @ H_ob[:3, :3]  # on its side: y_o horizontal
    assert tilt_from_vertical(far) > MAX_TILT
    assert rough_pose([np.linalg.solve(H0c, far)], H0c) is None
    assert rough_pose([], H0c) is None


@pytest.mark.parametrize(("q0", "seed", "marker"), [("a", 12, 2), ("b", 3, 1)])
def test_one_far_marker_gives_a_rough_pose_near_the_truth(q0, seed, marker) -> None:
    """(6.1a) seed 12 (the issue's run) and (6.1b) seed 3: vision rejects the single
    marker's pose, sends it as "rough" with its alternatives, and the support-plane choice
    of them is within 1 cm and 5 deg of the truth (measured 3.5 / 3.9 mm, 1.9 / 2.1 deg)."""
    w = World()
    try:
        H_ob = obj.random_object_pose(seed)
        w.reset(np.asarray(getattr(SCENARIO, f"q0_{q0}")), np.asarray(HAND.q_h0), H_ob)
        result = MarkerPoseEstimator().estimate(w.render(CAMERA))
        H0c = w.transform_camera_to_base()
    finally:
        w.close()
    assert not result.ok and result.marker_ids == [marker]
    msg = measurement_from_result(result, 1.0)
    assert msg.status == "rough" and msg.alternatives
    candidates = [matrix_from_pose(p) for p in (msg.pose_obj_in_cam, *msg.alternatives)]
    H = rough_pose(candidates, H0c)
    assert np.linalg.norm(H[:3, 3] - H_ob[:3, 3]) < 0.01
    assert _angle(H[:3, :3], H_ob[:3, :3]) < np.deg2rad(5.0)


def test_the_estimator_publishes_a_rough_pose_flagged_and_invalid() -> None:
    """Joint states, then a rough measurement: the estimates carry the rough pose with
    rough=True and valid=False; an ok measurement then gives a valid filter estimate,
    rough=False. A rough measurement once the filter runs changes nothing."""
    net = MemoryNetwork()
    robot = Robot()
    node = EstimatorNode(net.bus("estimator"), ObjectPoseFilter(FilterConfig(), robot),
                         NodeConfig(publish_rate=100.0, status_period=0.05))
    got: list = []
    peer = net.bus("peer")
    peer.subscribe(topics.OBJECT_POSE, lambda env, msg: got.append((env, msg)))
    states, poses = peer.publisher(topics.JOINT_STATE), peer.publisher(topics.CAMERA_POSE)
    q0 = np.asarray(SCENARIO.q0_a)
    H0c = robot.fk(q0, "camera")
    H_ob = obj.random_object_pose(12)
    H_co = np.linalg.solve(H0c, H_ob)
    mirror = H_ob.copy()
    mirror[:3, :3] = rot_x(np.deg2rad(40.0)) @ H_ob[:3, :3]

    def run(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            states.put(JointState(q=q0, qd=[0.0] * 7, tau_measured=[0.0] * 7, q_h=[0.0] * 7,
                                  qd_h=[0.0] * 7), stamp=k * 1e-3)

    try:
        run(0, 50)
        poses.put(CameraPoseMeasurement(
            status="rough", pose_obj_in_cam=pose_from_matrix(np.linalg.solve(H0c, mirror)),
            alternatives=[pose_from_matrix(H_co)], marker_ids=[2], n_points=4,
            image_stamp=0.04), stamp=0.04)
        run(50, 100)
        env, msg = got[-1]
        assert msg.rough and not env.valid
        np.testing.assert_allclose(matrix_from_pose(msg.pose_obj_in_base)[:3, 3],
                                   H_ob[:3, 3], atol=1e-9)
        assert msg.measurement_stamp == pytest.approx(0.04)
        assert node.counters["published_rough"] >= 4
        poses.put(CameraPoseMeasurement(status="ok", pose_obj_in_cam=pose_from_matrix(H_co),
                                        marker_ids=[1, 2, 3], n_points=12,
                                        image_stamp=0.099), stamp=0.099)
        run(100, 150)
        env, msg = got[-1]
        assert env.valid and not msg.rough
        n = node.counters["published_rough"]
        poses.put(CameraPoseMeasurement(status="rough", pose_obj_in_cam=pose_from_matrix(H_co),
                                        image_stamp=0.14), stamp=0.14)
        run(150, 200)
        assert node.counters["published_rough"] == n and got[-1][0].valid
        assert node.counters["rough_measurements"] == 2
    finally:
        node.close()
