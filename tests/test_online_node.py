"""The online update loop in the planner node over real Zenoh: a mocked estimator
publishes moving object estimates; a subscriber checks the streamed updates."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.bus import Bus, BusConfig
from models.grasp_object import random_object_pose
from models.params import SCENARIO
from schemas import topics
from schemas.perception import ObjectPoseEstimate
from schemas.planning import Plan, PlanOptions, PlanRequest, RevisionAck, TrajectoryUpdate
from schemas.types import Pose
from services.controller.reference import Reference
from services.planner.node import PlannerNode
from services.planner.planner import OfflinePlanner
from tests.waiting import OnlineLoopProbe, wait_until


def _pose(H: np.ndarray) -> Pose:
    x, y, z, w = Rotation.from_matrix(H[:3, :3]).as_quat()
    return Pose(position=H[:3, 3].tolist(), quat_wxyz=[w, x, y, z])


@pytest.fixture
def planner(offline_planner: OfflinePlanner) -> OfflinePlanner:
    """The session's default planner (tests/conftest.py)."""
    return offline_planner


def _wait_for_planner(peer: Bus, pub) -> None:
    """The planner node is up (it beats only after declaring what it serves) and its
    estimate subscription matches ``pub``."""
    up = threading.Event()
    peer.subscribe(topics.STATUS, lambda env, st: up.set() if st.service == "planner" else None)
    wait_until(up.is_set, 10.0, "the planner's heartbeat")
    assert pub.wait_for_subscribers(10.0)


def _offline_plan(peer: Bus, request_id: str, t_start: float) -> tuple[np.ndarray, Plan]:
    """The object of pose seed 0 and the planner's offline plan for it from (6.1a),
    starting at ``t_start`` [s]; asserts the plan succeeded."""
    H = random_object_pose(0)
    _, plan = peer.query(topics.PLAN_REQUEST, PlanRequest(
        request_id=request_id, q0=list(SCENARIO.q0_a), pose_obj_in_base=_pose(H),
        t_start=t_start, options=PlanOptions(deadline_s=30.0)), timeout=60.0)
    assert plan.ok
    return H, plan


def test_updates_stream_with_consistent_versions(planner, free_port, namespace) -> None:
    node_bus = Bus(BusConfig.loopback(namespace, "planner", listen_port=free_port))
    peer = Bus(BusConfig.loopback(namespace, "peer", connect_ports=(free_port,)))
    node = PlannerNode(node_bus, planner)
    updates: list[TrajectoryUpdate] = []
    plans: list[Plan] = []
    got = threading.Event()
    peer.subscribe(topics.UPDATE, lambda env, m: (updates.append(m), got.set()))
    peer.subscribe(topics.PLAN, lambda env, m: plans.append(m))
    pub = peer.publisher(topics.OBJECT_POSE)
    probe = OnlineLoopProbe(node.online)
    try:
        _wait_for_planner(peer, pub)
        t0 = 1.0
        H, plan = _offline_plan(peer, "on", t0)
        ref = Reference()
        ref.set_plan(plan)
        T1 = next(s.duration for s in plan.segments if s.name == "approach")
        cov = np.eye(6).ravel().tolist()
        # invalid estimates are ignored; then the object drifts 1 mm per 0.1 s sim
        pub.put(ObjectPoseEstimate(pose_obj_in_base=_pose(H), covariance=cov,
                                   age_of_last_measurement=0.0), stamp=t0, valid=False)
        stamps = np.arange(t0 + 0.2, t0 + 0.95 * T1, 0.1)
        for i, t in enumerate(stamps):
            Hi = H.copy()
            Hi[:3, 3] += np.array([0.001, -0.0005, 0.0]) * (i + 1)
            pub.put(ObjectPoseEstimate(pose_obj_in_base=_pose(Hi), covariance=cov,
                                       age_of_last_measurement=0.0), stamp=float(t))
            # the next estimate once this one is handled (the invalid one counts too)
            wait_until(lambda n=i + 2: probe.idle(n), 10.0, f"estimate {i + 1} handled",
                       observe=lambda: probe.handed)
        wait_until(lambda: len(updates) == probe.emitted(), 10.0,
                   "every published update received", observe=lambda: len(updates))
        assert len(updates) >= 3
        base = plan.revision
        for u in updates:  # a chain: each builds on the previous
            assert u.base_revision == base and u.revision > u.base_revision
            base = u.revision
            assert {s.name for s in u.segments} == {"approach", "grasp", "retreat", "fingers"}
            ref.add_update(u, now=u.valid_from - 0.05)  # the controller accepts each
        assert ref.counters["updates_accepted"] == len(updates)
        assert any(min(s.t_start for s in u.segments if s.name == "grasp") > 0 for u in updates)
        c = node.online.counters
        assert c["updates_published"] == len(updates)
        # the offline queryable still answers while the loop runs
        _, plan2 = peer.query(topics.PLAN_REQUEST, PlanRequest(
            request_id="again", q0=list(SCENARIO.q0_a), pose_obj_in_base=_pose(H),
            t_start=50.0, options=PlanOptions(deadline_s=30.0)), timeout=60.0)
        assert plan2.ok and plan2.revision > updates[-1].revision
    finally:
        node.close()
        peer.close()
        node_bus.close()


def test_a_restarted_controller_gets_its_reference_again(planner, free_port, namespace) -> None:
    """The controller's feedback goes from 'accepted = the plan' to 'no plan at all' (it
    restarted): the loop re-sends the reference the controller had as a new plan
    revision with the same segments, once, and bases its next updates on it."""
    node_bus = Bus(BusConfig.loopback(namespace, "planner", listen_port=free_port))
    peer = Bus(BusConfig.loopback(namespace, "controller", connect_ports=(free_port,)))
    node = PlannerNode(node_bus, planner)
    plans: list[Plan] = []
    peer.subscribe(topics.PLAN, lambda env, m: plans.append(m))
    pub = peer.publisher(topics.OBJECT_POSE)
    acks = peer.publisher(topics.REVISION_ACK)
    probe = OnlineLoopProbe(node.online)
    try:
        _wait_for_planner(peer, pub)
        assert acks.wait_for_subscribers(10.0)
        H, plan = _offline_plan(peer, "re", 1.0)
        cov = np.eye(6).ravel().tolist()

        def feedback(accepted: int | None) -> None:
            n = node.online.counters["revision_feedback"] + 1
            acks.put(RevisionAck(result="report", accepted=accepted, active=accepted,
                                 seen=accepted), stamp=1.5)
            wait_until(lambda: node.online.counters["revision_feedback"] >= n, 10.0,
                       "the ack at the loop",
                       observe=lambda: node.online.counters["revision_feedback"])

        feedback(plan.revision)
        feedback(None)  # restarted
        pub.put(ObjectPoseEstimate(pose_obj_in_base=_pose(H), covariance=cov,
                                   age_of_last_measurement=0.0), stamp=1.5)
        wait_until(lambda: len(plans) >= 2, 10.0, "the re-sent plan",
                   observe=lambda: [p.request_id for p in plans])
        assert len(plans) == 2, plans
        resent = plans[-1]
        assert resent.revision > plan.revision and resent.request_id == "re-resume"
        for a, b in zip(sorted(plan.segments, key=lambda s: s.name),
                        sorted(resent.segments, key=lambda s: s.name), strict=True):
            assert a.name == b.name and a.t_start == pytest.approx(b.t_start)
            np.testing.assert_allclose(a.control_points, b.control_points, atol=1e-12)
        assert node.online.counters["plans_resent"] == 1
        assert node.online._base_revision == resent.revision
        feedback(None)  # still without a plan: only a new restart re-sends
        pub.put(ObjectPoseEstimate(pose_obj_in_base=_pose(H), covariance=cov,
                                   age_of_last_measurement=0.0), stamp=1.6)
        # once the loop has handled that estimate, a re-send would have been counted
        wait_until(lambda: probe.idle(2), 10.0, "the second estimate handled",
                   observe=lambda: probe.handed)
        assert node.online.counters["plans_resent"] == 1
    finally:
        node.close()
        peer.close()
        node_bus.close()
