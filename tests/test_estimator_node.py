"""The estimator node with mocked sim and vision peers: over real Zenoh on loopback
(``stack``) and on the in-memory bus (``memory_stack``: synchronous delivery, the same
wire format)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from common.bus import Bus, BusConfig, BusLike, MemoryBus, MemoryNetwork
from common.convert import matrix_from_pose, pose_from_matrix
from models.params import SCENARIO
from models.robot import Robot
from models.rotations import homogeneous, rot_x
from schemas import topics
from schemas.perception import CameraPoseMeasurement
from schemas.robot import JointState
from schemas.topics import reliable
from services.estimator.ekf import FilterConfig, ObjectPoseFilter
from services.estimator.node import EstimatorNode, NodeConfig
from tests.waiting import LOADED_S, HandledCounter, wait_until

DT = 1e-3
CONFIG = FilterConfig(max_age=0.3)


class Peer:
    """Fake sim (joint states) and fake vision (camera poses); records the estimates."""

    def __init__(self, bus: BusLike, robot: Robot, pause: float = 1.0) -> None:
        self.bus = bus
        self.pause = pause  # paces the joint-state stream (0: in-memory bus)
        self.settle: Callable[[], None] = lambda: None  # waits until all is delivered
        self.robot = robot
        self.q0 = np.asarray(SCENARIO.q0_a)
        self.A = np.deg2rad([5, 4, 5, 6, 5, 8, 10])
        self.w = np.array([2.0, 2.5, 1.8, 3.0, 2.2, 3.5, 2.8])
        self.transform_object_to_base = robot.fk(self.q0, "camera") @ homogeneous(
            rot_x(np.pi - 0.2), [0.01, 0.02, 0.4])
        # lossless, as the synchronised sim publishes: a dropped last state is no gap
        self.pub_state = bus.publisher(reliable(topics.JOINT_STATE))
        self.pub_pose = bus.publisher(topics.CAMERA_POSE)
        self.estimates: list = []
        self.statuses: list = []
        self.lock = threading.Lock()
        bus.subscribe(topics.OBJECT_POSE, self._on_estimate)
        bus.subscribe(topics.STATUS, lambda env, st: self.statuses.append(st))

    def _on_estimate(self, env, msg) -> None:
        with self.lock:
            self.estimates.append((env, msg))

    def joint(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.q0 + self.A * np.sin(self.w * t), self.A * self.w * np.cos(self.w * t)

    def object_to_camera(self, t: float) -> np.ndarray:
        H0c = self.robot.fk(self.joint(t)[0], "camera")
        return np.linalg.inv(H0c) @ self.transform_object_to_base

    def send_states(self, k0: int, k1: int) -> None:
        for k in range(k0, k1):
            q, qd = self.joint(k * DT)
            self.pub_state.put(JointState(q=q, qd=qd, tau_measured=[0.0] * 7, q_h=[0.0] * 7,
                                          qd_h=[0.0] * 7), stamp=k * DT)
            time.sleep(0.0005 * self.pause)  # a stream, not a burst
        self.settle()

    def send_pose(self, stamp: float, H: np.ndarray | None) -> None:
        if H is None:
            msg = CameraPoseMeasurement(status="no_detection", image_stamp=stamp)
        else:
            msg = CameraPoseMeasurement(status="ok", pose_obj_in_cam=pose_from_matrix(H),
                                        marker_ids=[1, 2], n_points=8, image_stamp=stamp)
        self.pub_pose.put(msg, stamp=stamp)
        self.settle()

    def last(self):
        with self.lock:
            return self.estimates[-1]


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.fixture
def stack(free_port: int, namespace: str, robot: Robot):
    est_bus = Bus(BusConfig.loopback(namespace, "estimator", listen_port=free_port))
    peer_bus = Bus(BusConfig.loopback(namespace, "peer", connect_ports=(free_port,)))
    node = EstimatorNode(est_bus, ObjectPoseFilter(CONFIG, robot),
                         NodeConfig(publish_rate=100.0, status_period=0.05))
    peer = Peer(peer_bus, robot)
    assert peer.pub_state.wait_for_subscribers(LOADED_S)
    assert peer.pub_pose.wait_for_subscribers(LOADED_S)
    assert node._pub.wait_for_subscribers(LOADED_S)
    assert node.heartbeat._pub.wait_for_subscribers(LOADED_S)
    states, poses = HandledCounter(node._sub_state), HandledCounter(node._sub_pose)

    def delivered() -> bool:
        """The node handled all that the peer sent and the peer got every estimate."""
        return (states.n == peer.pub_state._seq and poses.n == peer.pub_pose._seq
                and len(peer.estimates) == node.counters["published"])

    peer.settle = lambda: wait_until(
        delivered, 10.0, "the states and poses handled, the estimates received",
        observe=lambda: (states.n, peer.pub_state._seq, poses.n, peer.pub_pose._seq,
                         len(peer.estimates), node.counters["published"]))
    yield node, peer
    node.stop()
    peer_bus.close()
    est_bus.close()


@pytest.fixture
def memory_stack(robot: Robot):
    net = MemoryNetwork()
    node = EstimatorNode(net.bus("estimator"), ObjectPoseFilter(CONFIG, robot),
                         NodeConfig(publish_rate=100.0, status_period=0.05))
    yield node, Peer(net.bus("peer"), robot, pause=0.0)
    node.close()


def test_valid_flag_transitions(stack) -> None:
    """Invalid before the first measurement, valid after it, invalid past max_age."""
    node, peer = stack
    peer.send_states(0, 100)
    env, msg = peer.last()
    assert not env.valid and env.stamp == pytest.approx(0.09)
    assert msg.age_of_last_measurement == pytest.approx(0.09)
    assert 8 <= len(peer.estimates) <= 10  # 100 Hz in sim time
    peer.send_pose(0.099, peer.object_to_camera(0.099))
    peer.send_states(100, 200)
    env, msg = peer.last()
    assert env.valid and env.stamp == pytest.approx(0.19)
    err = matrix_from_pose(msg.pose_obj_in_base)[:3, 3] - peer.transform_object_to_base[:3, 3]
    assert np.linalg.norm(err) < 1e-5  # exact measurement, then pure prediction
    peer.send_pose(0.2, None)  # no detection: only ages the estimate
    peer.send_states(200, 420)
    env, msg = peer.last()
    assert not env.valid and msg.age_of_last_measurement > 0.3
    assert node.counters["no_detection"] == 1
    st = node.status()
    assert st.state == "degraded" and st.counters["measurements_accepted"] == 1


def test_malformed_bytes_are_counted_not_fatal(memory_stack) -> None:
    node, peer = memory_stack
    peer.send_states(0, 50)
    for topic in (topics.JOINT_STATE, topics.CAMERA_POSE):
        peer.bus.put_raw(topic.key, b"\x00garbage")
    peer.send_pose(-5.0, peer.object_to_camera(0.0))  # well-formed but far too old
    peer.send_pose(0.049, peer.object_to_camera(0.049))
    peer.send_states(50, 100)
    st = node.status()
    assert st.counters["joint_state_decode_errors"] == 1
    assert st.counters["camera_pose_decode_errors"] == 1
    assert st.counters["measurements_stale"] == 1
    assert st.counters["measurements_accepted"] == 1
    assert peer.last()[0].valid
    node.heartbeat.publish()
    assert any(s.service == "estimator" and s.counters.get("joint_state_decode_errors") == 1
               for s in peer.statuses)


def test_delayed_measurement_through_the_node(stack, robot: Robot) -> None:
    """A pose stamped 150 ms before its arrival gives the on-time result of the filter."""
    node, peer = stack
    peer.send_states(0, 100)
    peer.send_pose(0.05, peer.object_to_camera(0.05))
    peer.send_states(100, 300)
    H_m = peer.object_to_camera(0.15)
    H_m[:3, 3] += [0.004, -0.003, 0.006]  # a noisy measurement at t = 0.15 s
    peer.send_pose(0.15, H_m)  # arrives at t = 0.299 s
    peer.send_states(300, 320)
    env, msg = peer.last()
    assert env.valid and node.filter.counters["measurements_accepted"] == 2
    # the estimate names the image it rests on (exposure 0.15 s), not its arrival
    assert msg.measurement_stamp == pytest.approx(0.15)
    # reference: the same data through the filter, measurements applied on time
    ref = ObjectPoseFilter(CONFIG, robot)
    for k in range(0, 320):
        ref.on_joint_state(k * DT, *peer.joint(k * DT))
        if k == 50:
            ref.on_measurement(0.05, peer.object_to_camera(0.05))
        if k == 150:
            ref.on_measurement(0.15, H_m)
        if k == round(env.stamp / DT):
            expected = ref.estimate().transform_object_to_base
    got = matrix_from_pose(msg.pose_obj_in_base)
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert node.filter.counters["replayed_predictions"] >= 149
    # a naive update at arrival would differ by millimetres (the camera moved)
    naive = ObjectPoseFilter(CONFIG, robot)
    for k in range(0, 300):
        naive.on_joint_state(k * DT, *peer.joint(k * DT))
        if k == 50:
            naive.on_measurement(0.05, peer.object_to_camera(0.05))
    naive.on_measurement(0.299, H_m)
    assert np.abs(naive.estimate().transform_object_to_base - expected).max() > 1e-3


def test_time_reversal_starts_a_new_episode() -> None:
    """Sim time running backwards resets the filter; old-episode measurements are dropped."""
    with MemoryBus(BusConfig(run_id="memory", source="estimator")) as bus:
        node = EstimatorNode(bus)
        from schemas.robot import JointState

        class Env:
            def __init__(self, stamp: float) -> None:
                self.stamp = stamp

        state = JointState(q=[0.0] * 7, qd=[0.0] * 7, tau_measured=[0.0] * 7,
                           q_h=[0.0] * 7, qd_h=[0.0] * 7)
        node._on_joint_state(Env(5.0), state)
        node._on_joint_state(Env(0.0), state)
        assert node.counters["episodes"] == 1
        from schemas.perception import CameraPoseMeasurement
        from schemas.types import Pose

        old = CameraPoseMeasurement(status="ok", image_stamp=4.9, n_points=12,
                                    pose_obj_in_cam=Pose(position=[0, 0, 0.8],
                                                         quat_wxyz=[1, 0, 0, 0]))
        node._on_camera_pose(Env(4.9), old)
        assert node.counters["measurements_from_old_episode"] == 1
        assert node.filter.estimate() is None


def test_false_detections_are_gated_and_counted(stack) -> None:
    """Every second pose 5 or 50 cm off (as vision's ``false`` fault): all rejected by the
    gates, counted in the heartbeat; the published estimate stays within 1 mm."""
    node, peer = stack
    rng = np.random.default_rng(3)
    peer.send_states(0, 50)
    k = 50
    for n in range(8):
        t = (k - 1) * DT
        H = peer.object_to_camera(t)
        if n % 2:
            d = rng.normal(size=3)
            H[:3, 3] += (0.05 if n % 4 == 1 else 0.5) * d / np.linalg.norm(d)
        peer.send_pose(t, H)
        peer.send_states(k, k + 50)
        k += 50
        env, msg = peer.last()
        err = matrix_from_pose(msg.pose_obj_in_base)[:3, 3] - peer.transform_object_to_base[:3, 3]
        assert env.valid and np.linalg.norm(err) < 1e-3, (n, np.linalg.norm(err))
    st = node.status()
    assert st.counters["measurements_gated"] == 4
    assert st.counters["measurements_gated_distance"] + st.counters[
        "measurements_gated_chi2"] == 4
    assert st.counters["reinitialisations"] == 0
    assert st.counters["measurements_accepted"] == 4


def test_rerun_recording_of_the_estimator_verifies(robot: Robot, tmp_path) -> None:
    """Estimated pose, covariance traces and gate decisions go into estimator.rrd."""
    from common.recording import Recorder, verify_recording

    rec = Recorder("estimator", tmp_path, "test-recording")
    with MemoryBus(BusConfig(run_id="memory", source="estimator")) as bus:
        node = EstimatorNode(bus, ObjectPoseFilter(CONFIG, robot), recorder=rec)
        peer = Peer(bus, robot)

        class Env:
            def __init__(self, stamp: float) -> None:
                self.stamp = stamp

        for k in range(300):
            q, qd = peer.joint(k * DT)
            node._on_joint_state(Env(k * DT), JointState(
                q=q, qd=qd, tau_measured=[0.0] * 7, q_h=[0.0] * 7, qd_h=[0.0] * 7))
            if k % 50 == 49:
                H = peer.object_to_camera(k * DT)
                if k == 199:
                    H[:3, 3] += [0.0, 0.0, 0.1]  # one false detection: gated
                node._on_camera_pose(Env(k * DT), CameraPoseMeasurement(
                    status="ok", pose_obj_in_cam=pose_from_matrix(H), marker_ids=[1, 2],
                    n_points=8, image_stamp=k * DT))
    rec.close()
    assert node.filter.counters["measurements_gated"] == 1
    path = tmp_path / "estimator.rrd"
    assert path.stat().st_size > 1000
    assert verify_recording(path)
