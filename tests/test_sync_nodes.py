"""The stages of the deterministic lockstep (issue 19) with mocked peers on the in-memory
bus: what a stage publishes depends on sim-time stamps only, never on when an input
happens to arrive."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.bus import MemoryNetwork
from common.convert import pose_from_matrix
from common.sync import HANDLE_LOOKAHEAD, SIM_START_EPISODE, VISION_LATENCY, SyncConfig
from models.params import HAND, SCENARIO
from models.robot import Robot
from schemas import topics
from schemas.perception import CameraPoseMeasurement, ObjectPoseEstimate
from schemas.robot import JointState
from schemas.system import SyncProgress
from services.controller.core import ControllerCore
from services.controller.node import ControllerNode
from services.estimator.ekf import FilterConfig, ObjectPoseFilter
from services.estimator.node import EstimatorNode, NodeConfig
from services.planner.online_node import OnlineUpdateLoop
from tests.controller_plans import joint_move_plan
from tests.test_estimator_node import Peer
from tests.waiting import LOADED_S, wait_until

DT = 1e-3
EPISODE = SIM_START_EPISODE + 1  # an episode the launcher asked for: the gates are on
RELEASE_STEP = 30  # frame 1 goes out at 30 ms, exposed at 10 ms
DUE = RELEASE_STEP * DT + VISION_LATENCY  # [s sim] its measurement enters then


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


class SyncPeer(Peer):
    """The fake sim and vision of a synchronised episode: joint states that count the
    released frames, measurements numbered by frame."""

    def state(self, k: int) -> None:
        q, qd = self.joint(k * DT)
        self.pub_state.put(JointState(q=q, qd=qd, tau_measured=[0.0] * 7, q_h=[0.0] * 7,
                                      qd_h=[0.0] * 7, episode=EPISODE,
                                      frames_released=int(k >= RELEASE_STEP)), stamp=k * DT)

    def measurement(self) -> None:
        t_exp = 0.010
        self.pub_pose.put(CameraPoseMeasurement(
            status="ok", pose_obj_in_cam=pose_from_matrix(self.object_to_camera(t_exp)),
            marker_ids=[1, 2], n_points=8, image_stamp=t_exp, episode=EPISODE,
            frame_index=1, release_stamp=RELEASE_STEP * DT), stamp=t_exp)

    def published(self) -> list[tuple[float, bool, tuple]]:
        with self.lock:
            return [(env.stamp, env.valid, tuple(msg.pose_obj_in_base.position))
                    for env, msg in self.estimates]


def _node(robot: Robot, timeout: float = 20.0) -> tuple[EstimatorNode, SyncPeer]:
    net = MemoryNetwork()
    node = EstimatorNode(net.bus("estimator"), ObjectPoseFilter(FilterConfig(max_age=0.3),
                                                                robot),
                         NodeConfig(publish_rate=100.0, status_period=0.05,
                                    sync=SyncConfig(enabled=True, timeout=timeout)))
    return node, SyncPeer(net.bus("peer"), robot, pause=0.0)


def _run(robot: Robot, measurement_late: bool) -> list[tuple[float, bool, tuple]]:
    node, peer = _node(robot)
    try:
        if not measurement_late:
            for k in range(RELEASE_STEP + 1):
                peer.state(k)
            peer.measurement()  # long before it is due
            for k in range(RELEASE_STEP + 1, 201):
                peer.state(k)
        else:
            for k in range(201):  # the whole stream first: the worker must stop at DUE
                peer.state(k)
            wait_until(lambda: peer.published() and peer.published()[-1][0] >= DUE - 0.011,
                       10.0, "the estimates up to the due time")
            time.sleep(0.3)
            stamps = [s for s, _, _ in peer.published()]
            assert max(stamps) < DUE - 1e-9, "an estimate went out before its measurement"
            peer.measurement()
        wait_until(lambda: len(peer.published()) == 21, 10.0, "21 estimates (0 ... 0.2 s)",
                   observe=lambda: len(peer.published()))
        assert node.counters["sync_timeouts"] == 0
        return peer.published()
    finally:
        node.close()


def test_a_measurement_enters_at_its_due_time_however_late_it_arrives(robot: Robot) -> None:
    early = _run(robot, measurement_late=False)
    late = _run(robot, measurement_late=True)
    assert early == late  # the same figures, bit for bit
    valid = [s for s, v, _ in early if v]
    assert valid and min(valid) == pytest.approx(DUE, abs=1e-9)  # not before it was due


def test_a_measurement_that_never_comes_times_out_counted(robot: Robot) -> None:
    node, peer = _node(robot, timeout=0.3)
    try:
        for k in range(201):
            peer.state(k)
        wait_until(lambda: len(peer.published()) == 21, 10.0, "the stream goes on")
        assert node.counters["sync_timeouts"] == 1
        assert node.counters["sync_frames_missed"] == 1
        assert not any(v for _, v, _ in peer.published())
        peer.measurement()  # too late: dropped, counted
        wait_until(lambda: node.counters["sync_measurements_late"] == 1, LOADED_S, "late counted")
    finally:
        node.close()


def test_the_first_episode_waits_for_nothing(robot: Robot) -> None:
    """Before the first reset request nothing waits (the launcher decides nothing)."""
    node, peer = _node(robot, timeout=30.0)
    try:
        pub = peer.pub_state
        for k in range(101):
            q, qd = peer.joint(k * DT)
            pub.put(JointState(q=q, qd=qd, tau_measured=[0.0] * 7, q_h=[0.0] * 7,
                               qd_h=[0.0] * 7, episode=SIM_START_EPISODE,
                               frames_released=int(k >= RELEASE_STEP)), stamp=k * DT)
        wait_until(lambda: len(peer.published()) == 11, LOADED_S, "11 estimates without waiting")
        assert node.counters["sync_timeouts"] == 0
    finally:
        node.close()


# ------------------------------------------------------------------ controller
Q0 = np.asarray(SCENARIO.q0_a)
Q1 = Q0 + np.deg2rad([10.0, 5.0, 0.0, 10.0, 0.0, -5.0, 10.0])


class ControllerPeers:
    """A synchronised controller with a fake sim and a fake planner."""

    def __init__(self, timeout: float = 20.0) -> None:
        net = MemoryNetwork()
        self.node = ControllerNode(net.bus("controller"), ControllerCore(Robot()),
                                   status_period=0.05,
                                   sync=SyncConfig(enabled=True, timeout=timeout))
        bus = net.bus("peer")
        self.torques: list[tuple[float, object]] = []
        self.acks: list[tuple[float, object]] = []
        bus.subscribe(topics.TORQUE, lambda env, m: self.torques.append((env.stamp, m)))
        bus.subscribe(topics.REVISION_ACK, lambda env, m: m.result != "report"
                      and self.acks.append((env.stamp, m)))
        self.pub = {t.key: bus.publisher(t) for t in (topics.JOINT_STATE, topics.PLAN,
                                                      topics.UPDATE, topics.PLANNER_PROGRESS)}

    def state(self, k: int) -> None:
        self.pub[topics.JOINT_STATE.key].put(
            JointState(q=Q0, qd=np.zeros(7), tau_measured=np.zeros(7), q_h=HAND.q_h0,
                       qd_h=np.zeros(7), episode=EPISODE), stamp=k * DT)

    def progress(self, stamp: float) -> None:
        self.pub[topics.PLANNER_PROGRESS.key].put(
            SyncProgress(service="planner", episode=EPISODE, stamp=stamp), stamp=stamp)

    def close(self) -> None:
        self.node.close()


def test_the_controller_answers_a_state_only_after_the_planners_progress() -> None:
    peers = ControllerPeers()
    try:
        for k in range(0, 121):
            peers.state(k)
        # nothing is stamped before 0: the states up to the lookahead need no progress
        n_free = int(round(HANDLE_LOOKAHEAD / DT))
        wait_until(lambda: len(peers.torques) == n_free, LOADED_S, "the torques before 50 ms",
                   observe=lambda: len(peers.torques))
        time.sleep(0.2)
        assert len(peers.torques) == n_free
        peers.progress(0.05)  # the states up to 100 ms may be answered now
        wait_until(lambda: len(peers.torques) == 101, LOADED_S, "the torques up to 100 ms",
                   observe=lambda: len(peers.torques))
        time.sleep(0.2)
        assert len(peers.torques) == 101
        assert [m.step for _, m in peers.torques] == list(range(101))
        peers.progress(1.0)
        wait_until(lambda: len(peers.torques) == 121, LOADED_S, "all torques")
    finally:
        peers.close()


@pytest.mark.parametrize("early", [True, False])
def test_a_plan_takes_effect_at_its_stamp_plus_the_lookahead(early: bool) -> None:
    """Sent long before its step or just in time, the plan is taken at the step of its
    stamp + HANDLE_LOOKAHEAD, and the feedback says so."""
    peers = ControllerPeers()
    stamp = 0.02
    plan = joint_move_plan(Q0, Q1, 1.0, 1.0, revision=3)
    try:
        peers.state(0)
        wait_until(lambda: peers.torques, LOADED_S, "the first torque")
        if early:
            peers.pub[topics.PLAN.key].put(plan, stamp=stamp)
        for k in range(1, 101):
            peers.state(k)
        wait_until(lambda: len(peers.torques) == 50, LOADED_S, "the torques before 50 ms")
        if not early:
            peers.pub[topics.PLAN.key].put(plan, stamp=stamp)
        peers.progress(0.06)
        wait_until(lambda: len(peers.torques) == 101, LOADED_S, "the torques up to 100 ms")
        assert [(round(t, 6), a.handled, a.result) for t, a in peers.acks] == [
            (round(stamp + HANDLE_LOOKAHEAD, 6), 3, "accepted")]
    finally:
        peers.close()


def test_a_state_sent_again_is_answered_once() -> None:
    peers = ControllerPeers()
    try:
        for k in (0, 1, 1, 2):
            peers.state(k)
        wait_until(lambda: len(peers.torques) == 3, LOADED_S, "three torques")
        time.sleep(0.1)
        assert [m.step for _, m in peers.torques] == [0, 1, 2]
    finally:
        peers.close()


# ------------------------------------------------------------------ planner
class PlannerPeers:
    """A synchronised online loop (no plan armed) with a fake estimator and launcher."""

    def __init__(self) -> None:
        net = MemoryNetwork()
        rev = iter(range(2, 100))
        self.loop = OnlineUpdateLoop(net.bus("planner"), lambda: next(rev),
                                     sync=SyncConfig(enabled=True, timeout=20.0))
        bus = net.bus("peer")
        self.progress: list[tuple[int, float]] = []
        bus.subscribe(topics.PLANNER_PROGRESS,
                      lambda env, m: self.progress.append((m.episode, round(m.stamp, 6))))
        self.pub_est = bus.publisher(topics.OBJECT_POSE)
        self.pub_launch = bus.publisher(topics.LAUNCH_PROGRESS)

    def estimate(self, stamp: float, episode: int = EPISODE) -> None:
        self.pub_est.put(ObjectPoseEstimate(pose_obj_in_base=pose_from_matrix(np.eye(4)),
                                            covariance=np.eye(6).ravel().tolist(),
                                            age_of_last_measurement=0.0, episode=episode),
                         stamp=stamp, valid=False)

    def launcher(self, stamp: float, final: bool = False) -> None:
        self.pub_launch.put(SyncProgress(service="launch", episode=EPISODE, stamp=stamp,
                                         final=final), stamp=stamp)


def test_the_planner_reports_progress_only_behind_the_launchers() -> None:
    peers = PlannerPeers()
    try:
        for i in range(11):
            peers.estimate(0.01 * i)
        time.sleep(0.3)
        assert peers.progress == []  # the launcher has decided nothing yet
        peers.launcher(0.05)
        wait_until(lambda: len(peers.progress) == 6, LOADED_S, "progress up to 50 ms",
                   observe=lambda: peers.progress)
        time.sleep(0.2)
        assert peers.progress == [(EPISODE, round(0.01 * i, 6)) for i in range(6)]
        peers.launcher(0.06, final=True)  # no more decisions this episode
        wait_until(lambda: len(peers.progress) == 11, LOADED_S, "progress up to 100 ms")
    finally:
        peers.loop.close()


def test_before_the_first_reset_the_planner_does_not_wait_for_the_launcher() -> None:
    peers = PlannerPeers()
    try:
        for i in range(5):
            peers.estimate(0.01 * i, episode=SIM_START_EPISODE)
        wait_until(lambda: len(peers.progress) == 5, LOADED_S, "progress without the launcher")
    finally:
        peers.loop.close()


def test_a_replan_is_armed_only_after_the_older_estimates_went_to_the_old_plan(
        monkeypatch) -> None:
    """A re-plan decided on the estimate s (launcher.replan) arms the loop only once
    every estimate before s was taken (for the plan it replaces), whatever the threads'
    timing: the loop's outputs do not depend on when the solve ended."""
    import threading

    from services.planner import online_node

    peers = PlannerPeers()
    monkeypatch.setattr(online_node.Snapshot, "of", staticmethod(lambda updater: None))
    peers.loop.updater = type("Stub", (), {"reset": lambda self, *a: None,
                                           "config": peers.loop.updater.config})()
    armed = threading.Event()
    try:
        for i in range(11):
            peers.estimate(0.01 * i)
        peers.launcher(0.03)  # 0.00-0.03 taken; 0.04 waits for the launcher
        wait_until(lambda: len(peers.progress) == 4, LOADED_S, "progress up to 30 ms")
        q0 = np.asarray(SCENARIO.q0_a)
        plan = joint_move_plan(q0, q0, 0.2, 1.0)
        worker = threading.Thread(target=lambda: (peers.loop.start(plan, np.eye(4), 0.08,
                                                                   EPISODE), armed.set()))
        worker.start()
        time.sleep(0.5)
        assert not armed.is_set()  # 0.04-0.07 are older than the re-plan's 0.08
        peers.launcher(0.07)  # the launcher's decisions before its re-plan
        assert armed.wait(LOADED_S)
        assert [s for _, s in peers.progress] == [round(0.01 * i, 6) for i in range(8)]
        worker.join(LOADED_S)
    finally:
        peers.loop.close()
