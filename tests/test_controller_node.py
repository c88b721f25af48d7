"""The controller node on the in-memory bus (synchronous delivery, the same wire
format) with mocked sim and planner peers. Over real Zenoh it runs in
tests/test_online_revisions.py, tests/test_controller_recording.py and
tests/test_malformed.py."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common.bus import MemoryNetwork
from models.params import HAND, SCENARIO
from models.robot import Robot
from schemas import topics
from schemas.robot import JointState
from services.controller.core import ControllerCore
from services.controller.node import ControllerNode
from tests.controller_plans import joint_move_plan, update_from
from tests.waiting import LOADED_S

Q0 = np.asarray(SCENARIO.q0_a)
Q1 = Q0 + np.deg2rad([10.0, 5.0, 0.0, 10.0, 0.0, -5.0, 10.0])


@pytest.fixture
def peers():
    net = MemoryNetwork()
    ctl_bus, peer_bus = net.bus("controller"), net.bus("sim")
    node = ControllerNode(ctl_bus, ControllerCore(Robot()), status_period=0.05)
    got = {"tau": [], "finger": [], "status": [], "ack": []}
    cond = threading.Condition()

    def keep(kind):
        def cb(env, msg):
            with cond:
                got[kind].append((env, msg))
                cond.notify_all()
        return cb

    peer_bus.subscribe(topics.TORQUE, keep("tau"))
    peer_bus.subscribe(topics.FINGER_VELOCITY, keep("finger"))
    peer_bus.subscribe(topics.STATUS, keep("status"))
    peer_bus.subscribe(topics.REVISION_ACK, keep("ack"))
    pubs = {t.key: peer_bus.publisher(t) for t in (topics.JOINT_STATE, topics.PLAN,
                                                   topics.UPDATE)}
    assert pubs[topics.JOINT_STATE.key].wait_for_subscribers(LOADED_S)
    yield node, pubs, got, cond, peer_bus
    node.close()
    peer_bus.close()
    ctl_bus.close()


def _state(pubs, t: float, q: np.ndarray = Q0) -> None:
    pubs[topics.JOINT_STATE.key].put(
        JointState(q=q, qd=np.zeros(7), tau_measured=np.zeros(7), q_h=HAND.q_h0,
                   qd_h=np.zeros(7)), stamp=t)


def _wait(cond, got, kind: str, n: int) -> None:
    with cond:
        assert cond.wait_for(lambda: len(got[kind]) >= n, timeout=5.0)


def test_answers_each_state_with_the_step_torque_and_holds_without_plan(peers) -> None:
    node, pubs, got, cond, _ = peers
    robot = Robot()
    for k in range(5):
        _state(pubs, k * 1e-3)
    _wait(cond, got, "tau", 5)
    steps = [m.step for _, m in got["tau"]]
    assert steps == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(got["tau"][0][1].tau, robot.gravity(Q0), atol=1e-9)
    _wait(cond, got, "status", 1)
    assert any("no plan" in s.message for _, s in got["status"])
    _wait(cond, got, "ack", 1)
    report = got["ack"][0][1]
    assert (report.result, report.handled, report.accepted, report.seen) == (
        "report", None, None, None)


def test_plan_tracked_and_bad_updates_rejected(peers) -> None:
    node, pubs, got, cond, _ = peers
    plan = joint_move_plan(Q0, Q1, 0.0, 1.0, revision=3)
    pubs[topics.PLAN.key].put(plan, stamp=0.0)
    _state(pubs, 0.1)
    seg = plan.segments[0]
    good = update_from(seg, Q1 + 0.005, 0.5, base_revision=3, revision=4)
    stale = update_from(seg, Q1, 0.6, base_revision=2, revision=5)
    past = update_from(seg, Q1, 0.05, base_revision=4, revision=6)
    for u in (good, good, stale, past):
        pubs[topics.UPDATE.key].put(u, stamp=0.1)
    c = node.core.reference.counters
    assert c["updates_accepted"] == 1
    assert c["rejected_duplicate"] == 1 and c["rejected_stale"] == 1
    assert c["rejected_past"] == 1
    assert node.core.counters["updates_rejected"] == 3
    # one typed acknowledgement per plan and update, at once, with the named reason
    answers = [(a.handled, a.result, a.reason, a.accepted, a.seen)
               for _, a in got["ack"] if a.result != "report"]
    assert answers == [(3, "accepted", "", 3, 3), (4, "accepted", "", 4, 4),
                       (4, "rejected", "duplicate", 4, 4), (5, "rejected", "stale", 4, 5),
                       (6, "rejected", "past", 4, 6)]
    # the status (published at once after each update) keeps the figures for observers
    with cond:
        assert cond.wait_for(lambda: any(s.counters.get("revision_seen") == 6
                                         for _, s in got["status"]), timeout=5.0)
    last = got["status"][-1][1].counters
    assert last["revision_accepted"] == 4 and last["revision_seen"] == 6
    for reason in ("stale", "out_of_order", "duplicate", "non_finite", "past"):
        assert f"rejected_{reason}" in last


def test_garbage_is_counted_and_time_reversal_drops_the_plan(peers) -> None:
    node, pubs, got, cond, peer_bus = peers
    pubs[topics.PLAN.key].put(joint_move_plan(Q0, Q1, 0.0, 1.0), stamp=0.0)
    peer_bus.put_raw(topics.UPDATE.key, b"DGRP\x00\x01junk")
    _state(pubs, 0.5)
    _state(pubs, 0.0)  # a new episode
    _wait(cond, got, "tau", 2)
    counters = node.bus.counters()[node.bus.key(topics.UPDATE.key)]
    assert counters.decode_errors == 1
    assert node.core.counters["episodes"] == 1
    assert node.core.reference.robot is None


def test_a_restarted_controller_joins_a_plan_under_way_only_near_it(peers) -> None:
    """A plan that started in the past is refused by a controller that has a plan; a
    controller without one (restarted) joins it when the reference at now is within
    RESUME_TOLERANCE of the measured state, and refuses it when the arm is elsewhere."""
    from services.controller.reference import plan_state_at

    node, pubs, got, cond, _ = peers
    plan = joint_move_plan(Q0, Q1, 0.0, 2.0, revision=4)
    t_now = 1.0  # mid-move: the reference moves fast here
    q_ref, _ = plan_state_at(plan, t_now)
    _state(pubs, t_now, q=Q0)  # the arm is elsewhere: refused
    pubs[topics.PLAN.key].put(plan, stamp=t_now)
    assert node.core.reference.robot is None
    assert node.core.counters["plans_resumed"] == 0 and node.core.counters["plans_rejected"] == 1
    _state(pubs, t_now + 1e-3, q=q_ref)  # the arm is at the reference: joined
    pubs[topics.PLAN.key].put(plan.model_copy(update={"revision": 5}), stamp=t_now)
    assert node.core.counters["plans_resumed"] == 1 and node.core.reference.revision == 5
    # with a plan, a plan in the past is refused again
    pubs[topics.PLAN.key].put(plan.model_copy(update={"revision": 6}), stamp=t_now)
    assert node.core.reference.revision == 5 and node.core.counters["plans_rejected"] == 2


def test_plan_acceptance_policy_as_a_pure_function() -> None:
    """plan_decision: a plan from now on is taken; one in the past only by a controller
    without a plan and only within RESUME_TOLERANCE of the measured state."""
    from services.controller.acceptance import RESUME_TOLERANCE, plan_decision
    from services.controller.reference import plan_state_at

    plan = joint_move_plan(Q0, Q1, 1.0, 2.0, revision=2)
    zero = np.zeros(7)
    assert plan_decision(plan, None, False, None, None).accept
    assert plan_decision(plan, 1.0, True, Q0, zero).accept  # starts now
    assert not plan_decision(plan.model_copy(update={"segments": []}), 0.0, False, Q0,
                             zero).accept
    q_ref, qd_ref = plan_state_at(plan, 2.0)
    held = plan_decision(plan, 2.0, True, q_ref, qd_ref)  # has a plan: never joins
    assert not held.accept and "starts at" in held.reason
    joined = plan_decision(plan, 2.0, False, q_ref, qd_ref)
    assert joined.accept and joined.resumed
    near = q_ref + 0.9 * RESUME_TOLERANCE[0]
    assert plan_decision(plan, 2.0, False, near, qd_ref).resumed
    far = plan_decision(plan, 2.0, False, q_ref + 2.0 * RESUME_TOLERANCE[0], qd_ref)
    assert not far.accept and "cannot be resumed" in far.reason
    assert not plan_decision(plan, 2.0, False, None, None).accept  # no joint state
