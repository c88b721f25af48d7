"""The estimator node and command line with the constant-velocity model (issue 17): the
velocities and their covariance go out in ``ObjectPoseEstimate`` only with that model."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.bus import MemoryNetwork
from common.convert import matrix_from_pose, pose_from_matrix
from common.node import ServiceContext
from common.recording import Recorder
from models.params import SCENARIO
from models.prediction import predict_pose
from models.robot import Robot
from models.rotations import homogeneous, rot_x
from schemas import topics
from schemas.perception import CameraPoseMeasurement, ObjectPoseEstimate
from schemas.robot import JointState
from services.estimator.__main__ import build, parser
from services.estimator.ekf import FilterConfig, ObjectPoseFilter
from services.estimator.node import EstimatorNode, NodeConfig

DT = 1e-3
VELOCITY = np.array([0.04, -0.03, 0.0])  # [m/s] base
STILL = FilterConfig(r_diag=(np.deg2rad(0.3) ** 2,) * 3 + (4e-6,) * 3, q_diag=(1e-6,) * 6)


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def _run_node(robot: Robot, config: FilterConfig) -> list[ObjectPoseEstimate]:
    """2 s of joint states (1 kHz, a slow arm motion) and exact measurements (10 Hz) of
    an object moving at VELOCITY, over the in-memory bus (the wire format)."""
    net = MemoryNetwork()
    node = EstimatorNode(net.bus("estimator"), ObjectPoseFilter(config, robot),
                         NodeConfig(publish_rate=50.0))
    peer = net.bus("peer")
    out: list[ObjectPoseEstimate] = []
    peer.subscribe(topics.OBJECT_POSE, lambda env, msg: out.append(msg))
    pub_state, pub_pose = peer.publisher(topics.JOINT_STATE), peer.publisher(topics.CAMERA_POSE)
    q0 = np.asarray(SCENARIO.q0_a)
    amp, om = np.deg2rad([3, 2, 3, 4, 3, 5, 6]), np.array([1.0, 1.3, 0.8, 1.5, 1.1, 1.7, 1.2])
    start = robot.fk(q0, "camera") @ homogeneous(rot_x(np.pi - 0.2), [0.01, 0.02, 0.4])
    try:
        for k in range(2001):
            t = k * DT
            q, qd = q0 + amp * np.sin(om * t), amp * om * np.cos(om * t)
            pub_state.put(JointState(q=q, qd=qd, tau_measured=[0.0] * 7, q_h=[0.0] * 7,
                                     qd_h=[0.0] * 7), stamp=t)
            if k % 100 == 0:
                H0o = start.copy()
                H0o[:3, 3] += VELOCITY * t
                H = np.linalg.inv(robot.fk(q, "camera")) @ H0o
                pub_pose.put(CameraPoseMeasurement(status="ok", pose_obj_in_cam=pose_from_matrix(H),
                                                   marker_ids=[1], n_points=4, image_stamp=t),
                             stamp=t)
    finally:
        node.close()
    return out


def test_the_moving_model_publishes_the_twist_and_its_covariance(robot: Robot) -> None:
    """The last estimate carries v (within 1 mm/s of the truth: exact measurements),
    w ~ 0 and a 12x12 covariance whose top-left 6x6 is ``covariance``; from it a reader
    predicts the pose 1 s ahead within 2 mm."""
    msgs = _run_node(robot, replace(STILL, motion_model="constant_velocity"))
    last = msgs[-1]
    assert last.linear_velocity is not None and last.angular_velocity is not None
    np.testing.assert_allclose(last.linear_velocity, VELOCITY, atol=1e-3)
    assert np.linalg.norm(last.angular_velocity) < 0.01
    C = last.motion_covariance_matrix()
    np.testing.assert_array_equal(C[:6, :6], last.covariance_matrix())
    H, cov = predict_pose(matrix_from_pose(last.pose_obj_in_base), last.linear_velocity,
                          last.angular_velocity, C, 1.0)
    H_now = matrix_from_pose(last.pose_obj_in_base)
    np.testing.assert_allclose(H[:3, 3], H_now[:3, 3] + VELOCITY, atol=2e-3)
    assert np.trace(cov[:3, :3]) > np.trace(C[:3, :3])
    # before the first measurement: the placeholder, without a twist
    assert msgs[0].linear_velocity is None and msgs[0].motion_covariance is None


def test_the_constant_turn_publishes_its_turn_rate_with_its_covariance_row(
        robot: Robot) -> None:
    """constant_turn: the message carries the turn rate (near 0 on this straight path)
    and the last row of the 13x13 covariance; reassembled, the 13x13 is the filter's
    (symmetric, its 12x12 block the message's motion_covariance), and the prediction
    from it is the straight line's within 2 mm; the constant-velocity model sends no
    turn rate."""
    msgs = _run_node(robot, replace(STILL, motion_model="constant_turn", planar=True))
    last = msgs[-1]
    assert last.turn_rate is not None and abs(last.turn_rate) < 0.05
    C13 = last.turn_motion_covariance_matrix()
    assert C13.shape == (13, 13) and C13[12, 12] > 0.0
    np.testing.assert_array_equal(C13, C13.T)
    np.testing.assert_array_equal(C13[:12, :12], last.motion_covariance_matrix())
    np.testing.assert_array_equal(C13[12], last.turn_covariance)
    H_now = matrix_from_pose(last.pose_obj_in_base)
    H, cov = predict_pose(H_now, last.linear_velocity, last.angular_velocity, C13, 1.0,
                          turn_rate=last.turn_rate)
    np.testing.assert_allclose(H[:3, 3], H_now[:3, 3] + VELOCITY, atol=2e-3)
    _, cov12 = predict_pose(H_now, last.linear_velocity, last.angular_velocity,
                            C13[:12, :12], 1.0, turn_rate=last.turn_rate)
    assert np.trace(cov[:3, :3]) > np.trace(cov12[:3, :3])  # the turn rate's spread
    cv = _run_node(robot, replace(STILL, motion_model="constant_velocity"))[-1]
    assert cv.turn_rate is None and cv.turn_motion_covariance_matrix() is None


def test_the_still_model_publishes_no_twist(robot: Robot) -> None:
    msgs = _run_node(robot, STILL)
    assert msgs and all(m.linear_velocity is None and m.angular_velocity is None
                        and m.motion_covariance is None for m in msgs)


def test_the_command_line_selects_the_motion_model() -> None:
    args = ["--run-id", "t", "--motion-model", "constant_velocity",
            "--q-linear-acceleration", "0.02", "--q-angular-acceleration", "0.03"]
    ns = parser().parse_args(args)
    assert parser().parse_args(["--run-id", "t"]).motion_model == "still"
    net = MemoryNetwork()
    node = build(ServiceContext("estimator", ns, net.bus("estimator"),
                                Recorder("estimator", None, ""), []))
    try:
        cfg = node.filter.config
        assert cfg.motion_model == "constant_velocity" and cfg.moving
        assert (cfg.q_linear_acceleration, cfg.q_angular_acceleration) == (0.02, 0.03)
    finally:
        node.close()
    turn = parser().parse_args(["--run-id", "t", "--motion-model", "constant_turn",
                                "--q-turn-acceleration", "0.004"])
    node = build(ServiceContext("estimator", turn, net.bus("estimator-2"),
                                Recorder("estimator", None, ""), []))
    try:
        cfg = node.filter.config
        assert cfg.turning and cfg.q_turn_acceleration == 0.004
    finally:
        node.close()
    with pytest.raises(SystemExit):
        parser().parse_args(["--run-id", "t", "--motion-model", "ballistic"])
