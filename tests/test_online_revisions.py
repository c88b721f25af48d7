"""The online loop and the controller over real Zenoh with a mocked estimator: the
revision feedback (a rejected update does not make the later ones stale) and the
planner's injected update faults (common.faults), each rejected by the controller by
reason while the good updates go on. No sim: the controller sees no joint states (its
clock stays at 0, so nothing is "past")."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.bus import Bus, BusConfig
from common.faults import parse_fault
from models.grasp_object import random_object_pose
from models.params import SCENARIO
from models.robot import Robot
from schemas import topics
from schemas.perception import ObjectPoseEstimate
from schemas.planning import PlanOptions, PlanRequest, TrajectoryUpdate
from schemas.types import Pose
from services.controller.core import ControllerCore
from services.controller.node import ControllerNode
from services.controller.reference import Reference
from services.planner.node import PlannerNode
from services.planner.planner import OfflinePlanner
from tests.waiting import OnlineLoopProbe, wait_until

T0 = 1.0  # [s sim] plan start


def _rev(revision: int | None) -> int:
    """A revision as the acks carry it (-1: none)."""
    return -1 if revision is None else revision


def _pose(H: np.ndarray) -> Pose:
    x, y, z, w = Rotation.from_matrix(H[:3, :3]).as_quat()
    return Pose(position=H[:3, 3].tolist(), quat_wxyz=[w, x, y, z])


class RejectFirstReference(Reference):
    """A reference whose first update is judged a jump (the real rejection path)."""

    def __init__(self) -> None:
        super().__init__()
        self.first_rejected: int | None = None

    def add_update(self, update: TrajectoryUpdate, now: float) -> None:
        if self.first_rejected is None:
            self.first_rejected = update.revision
            tol = self.jump_tolerance
            self.jump_tolerance = (-1.0, -1.0, -1.0)  # any difference is a jump
            try:
                super().add_update(update, now)
            finally:
                self.jump_tolerance = tol
        super().add_update(update, now)


@dataclass
class Run:
    plan_revision: int
    updates: list[TrajectoryUpdate] = field(default_factory=list)
    planner: dict[str, int] = field(default_factory=dict)
    controller: dict[str, int] = field(default_factory=dict)
    accepted_revision: int | None = None


@pytest.fixture
def planner(offline_planner: OfflinePlanner) -> OfflinePlanner:
    """The session's default planner (tests/conftest.py)."""
    return offline_planner


def _run(planner: OfflinePlanner, port: int, namespace: str, faults: list[str] = (),
         reference: Reference | None = None, window: float = 0.85) -> Run:
    """Plan, stream drifting estimates over [T0 + 0.2, T0 + window T1], collect."""
    node_bus = Bus(BusConfig.loopback(namespace, "planner", listen_port=port))
    ctl_bus = Bus(BusConfig.loopback(namespace, "controller", connect_ports=(port,)))
    peer = Bus(BusConfig.loopback(namespace, "peer", connect_ports=(port,)))
    node = PlannerNode(node_bus, planner)
    node.online.faults = [parse_fault(f) for f in faults]
    ctl = ControllerNode(ctl_bus, ControllerCore(Robot()), status_period=0.05)
    if reference is not None:
        ctl.core.reference = reference
    probe = OnlineLoopProbe(node.online)
    updates: list[TrajectoryUpdate] = []
    up: set[str] = set()
    peer.subscribe(topics.UPDATE, lambda env, m: updates.append(m))
    peer.subscribe(topics.STATUS, lambda env, st: up.add(st.service))
    pub = peer.publisher(topics.OBJECT_POSE)
    ref = ctl.core.reference

    def settled(n_sent: int) -> bool:
        """The loop handled every estimate, the controller judged every update on the
        wire, the peer got them all and the loop has the controller's newest ack."""
        if not probe.idle(n_sent):
            return False
        n = probe.emitted()
        judged = ref.counters["updates_accepted"] + sum(
            v for k, v in ref.counters.items() if k.startswith("rejected_"))
        seen = (_rev(ref.accepted_revision), _rev(ref.seen_revision))
        return judged == n and len(updates) == n and probe.feedback() == seen

    try:
        # the planner is up (it beats only after declaring everything it serves); the
        # controller is seen through the plan and the acks below
        wait_until(lambda: "planner" in up, 10.0, "the planner's heartbeat",
                   observe=lambda: set(up))
        assert pub.wait_for_subscribers(10.0)
        H = random_object_pose(0)
        _, plan = peer.query(topics.PLAN_REQUEST, PlanRequest(
            request_id="rev", q0=list(SCENARIO.q0_a), pose_obj_in_base=_pose(H), t_start=T0,
            options=PlanOptions(deadline_s=30.0)), timeout=60.0)
        assert plan.ok
        T1 = next(s.duration for s in plan.segments if s.name == "approach")
        wait_until(lambda: ref.revision == plan.revision and probe.feedback() is not None
                   and probe.feedback()[0] == plan.revision, 10.0,
                   "the plan accepted by the controller and acknowledged to the loop",
                   observe=lambda: (ref.revision, probe.feedback()))
        cov = np.eye(6).ravel().tolist()
        # one estimate per step, the next once the previous one's update was judged and
        # its feedback is back at the loop (the pace of a real stream, without sleeping)
        for i, t in enumerate(np.arange(T0 + 0.2, T0 + window * T1, 0.1)):
            Hi = H.copy()
            Hi[:3, 3] += np.array([0.001, -0.0005, 0.0]) * (i + 1)
            pub.put(ObjectPoseEstimate(pose_obj_in_base=_pose(Hi), covariance=cov,
                                       age_of_last_measurement=0.0), stamp=float(t))
            wait_until(lambda n=i + 1: settled(n), 10.0,
                       f"estimate {i + 1} handled, its updates judged and acknowledged",
                       observe=lambda: (probe.handed, probe.emitted(), dict(ref.counters),
                                        len(updates), probe.feedback()))
        return Run(plan.revision, list(updates), dict(node.online.counters),
                   {**ref.counters, **ctl.core.counters}, ref.accepted_revision)
    finally:
        node.close()
        ctl.close()
        peer.close()
        ctl_bus.close()
        node_bus.close()


def test_a_rejected_update_does_not_make_the_later_ones_stale(planner, free_port,
                                                             namespace) -> None:
    ref = RejectFirstReference()
    run = _run(planner, free_port, namespace, reference=ref)
    c = run.controller
    assert ref.first_rejected is not None and c["rejected_jump"] == 1
    assert run.planner["updates_rebased"] >= 1 and run.planner["revision_feedback"] > 0
    # at most the updates in flight when the rejection was reported are stale...
    assert c["rejected_stale"] <= 2
    # ...and the later ones are accepted, as a chain on the controller's revision
    assert c["updates_accepted"] >= 3
    assert run.accepted_revision == run.updates[-1].revision
    after = [u for u in run.updates if u.revision > ref.first_rejected]
    assert any(u.base_revision == run.plan_revision for u in after)  # rebased on the plan
    assert all(u.compute_wall_ms is not None and u.compute_wall_ms > 0 for u in run.updates)


def test_update_fail_keeps_the_plan_then_updates_resume(planner, free_port, namespace) -> None:
    run = _run(planner, free_port, namespace, faults=[f"update_fail@0-{T0 + 1.0}"])
    assert run.planner["updates_failed_fault"] >= 3
    assert all(u.valid_from > T0 + 1.0 for u in run.updates)  # none from the window
    assert run.controller["updates_accepted"] >= 2
    assert run.controller["updates_rejected"] == 0


def test_stale_copies_are_rejected_as_stale(planner, free_port, namespace) -> None:
    run = _run(planner, free_port, namespace, faults=["update_stale@0"])
    c = run.controller
    assert run.planner["fault_stale_copies"] >= 2
    assert c["rejected_stale"] == run.planner["fault_stale_copies"]
    assert c["updates_accepted"] == run.planner["updates_published"] >= 2
    assert run.planner["updates_rebased"] == 0  # the good chain was never broken


def test_duplicates_are_rejected_as_duplicate(planner, free_port, namespace) -> None:
    run = _run(planner, free_port, namespace, faults=["update_duplicate@0"])
    c = run.controller
    assert c["rejected_duplicate"] == run.planner["fault_duplicates"] >= 2
    assert c["updates_accepted"] == run.planner["updates_published"] >= 2
    assert c["rejected_stale"] == 0


def test_reordered_updates_are_rejected_and_the_loop_recovers(planner, free_port,
                                                              namespace) -> None:
    run = _run(planner, free_port, namespace, faults=[f"update_reorder@0-{T0 + 1.2}"])
    c = run.controller
    assert run.planner["fault_reordered"] >= 1
    # the newer one of a swapped pair arrives before the one it builds on: out of
    # order; the held one (on the accepted revision) is still accepted
    assert c["rejected_out_of_order"] >= 1
    assert c["rejected_stale"] == 0
    assert run.planner["updates_rebased"] >= 1
    # after the window the updates are accepted again
    assert c["updates_accepted"] >= 2
    assert run.accepted_revision == run.updates[-1].revision


def test_all_wire_faults_at_once_still_deliver_good_updates(planner, free_port,
                                                            namespace) -> None:
    """Stale copies, swapped pairs and duplicates for the whole approach (as the fault
    matrix of issue 7 injects them): every reason is counted, and the held update of
    each swapped pair (built on the accepted revision) keeps the reference moving."""
    run = _run(planner, free_port, namespace,
               faults=["update_stale@0", "update_reorder@0", "update_duplicate@0"])
    c = run.controller
    assert c["rejected_stale"] >= 1 and c["rejected_duplicate"] >= 1
    assert c["rejected_out_of_order"] >= 1
    assert c["updates_accepted"] >= 2
    assert c["rejected_past"] == c["rejected_jump"] == c["rejected_non_finite"] == 0
