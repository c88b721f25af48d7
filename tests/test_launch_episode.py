"""The episode's decisions (launcher.episode) without processes: whether to move to the
observation pose first, what is recorded of the move, and whether a plan reply can be
executed; observe_and_plan end to end against a scripted planner on a fake bus."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from launcher.episode import (  # noqa: E402
    OBSERVATION_POSE,
    at_pose,
    checked_plan,
    observation_move_record,
    observe_and_plan,
    plan_refusal,
    segments_span,
    wants_observation_move,
)
from launcher.errors import LaunchError  # noqa: E402
from launcher.observer import Observer  # noqa: E402
from models.params import SCENARIO  # noqa: E402
from schemas import topics  # noqa: E402
from schemas.planning import Plan, PlanFailure  # noqa: E402
from schemas.robot import JointState  # noqa: E402
from tests.fixtures import launch_recorded  # noqa: E402

PLAN_START = 3.222  # [s sim] the recorded plan's first segment


def failure(problem: str, reason: str = "infeasible") -> Plan:
    """A planner's typed failure reply."""
    return Plan(revision=0, request_id="r", segments=[],
                failure=PlanFailure(problem=problem, reason=reason))


def move_reply(t_start: float, duration: float) -> Plan:
    """A (4.46) move reply with one segment over [t_start, t_start + duration] [s sim]."""
    seg = launch_recorded.plan().segments[0].model_copy(
        update={"t_start": t_start, "duration": duration})
    return Plan(revision=1, request_id="r-observe", segments=[seg])


def joint_state(q) -> JointState:
    zero = [0.0] * 7
    return JointState(q=[float(v) for v in q], qd=zero, tau_measured=zero, q_h=zero,
                      qd_h=zero)


def observer(t: float, q, estimate_stamp: float | None) -> Observer:
    """An Observer at sim time ``t`` [s] with joints ``q`` and, unless None, a valid
    estimate (the recorded object pose) stamped ``estimate_stamp``."""
    obs = Observer()
    obs.state = (t, joint_state(q))
    if estimate_stamp is not None:
        pose = launch_recorded.observer().first_truth.pose_obj_in_base
        obs.estimate = (estimate_stamp, True, SimpleNamespace(pose_obj_in_base=pose))
    return obs


class ScriptedBus:
    """Answers the plan queries from ``plans`` in turn and the move query with ``move``;
    a move 'executes' at once: the arm is at its goal after the move's end and the
    estimator has a newer valid estimate."""

    def __init__(self, obs: Observer, plans: list[Plan], move: Plan | None = None,
                 settle: float = 0.5) -> None:
        self.obs, self.plans, self.move, self.settle = obs, list(plans), move, settle
        self.queries: list[tuple[str, object]] = []

    def query(self, spec, request, timeout: float | None = None):
        self.queries.append((spec.key, request))
        if spec is topics.PLAN_REQUEST:
            return None, self.plans.pop(0)
        assert spec is topics.MOVE_REQUEST and self.move is not None
        if self.move.ok:
            t = segments_span(self.move.segments)[1] + self.settle + 0.01
            _, _, est = self.obs.estimate or (0.0, True, SimpleNamespace(
                pose_obj_in_base=launch_recorded.observer().first_truth.pose_obj_in_base))
            self.obs.state = (t, joint_state(request.q_goal))
            self.obs.estimate = (t + 0.01, True, est)
        return None, self.move

    def keys(self) -> list[str]:
        return [k for k, _ in self.queries]


def args(**changes: object) -> argparse.Namespace:
    base = dict(q0="a", plan_lead=3.0, plan_timeout=1.0, observe_timeout=0.3,
                execute_timeout=0.5, look_after=2.0, no_observation_move=False, settle=0.5)
    return argparse.Namespace(**{**base, **changes})


def run(obs: Observer, bus: ScriptedBus, **changes: object):
    result: dict = {}
    plan, H_est = observe_and_plan(bus, obs, args(**changes), "run-x", result, lambda: None)
    return plan, H_est, result


PLAN_KEY, MOVE_KEY = topics.PLAN_REQUEST.key, topics.MOVE_REQUEST.key


# ------------------------------------------------------------------ pure decisions
def test_segments_span_covers_every_segment() -> None:
    span = segments_span(launch_recorded.plan().segments)
    assert span == pytest.approx((PLAN_START, PLAN_START + 8.5), abs=1e-6)


def test_at_pose_needs_every_joint_within_the_tolerance() -> None:
    assert at_pose(OBSERVATION_POSE, OBSERVATION_POSE)
    off = OBSERVATION_POSE.copy()
    off[6] += 0.009
    assert at_pose(off, OBSERVATION_POSE)
    off[6] += 0.002  # 0.011 rad off in one joint
    assert not at_pose(off, OBSERVATION_POSE)
    assert not at_pose(np.asarray(SCENARIO.q0_b), OBSERVATION_POSE)


def test_only_an_object_outside_the_image_asks_for_the_observation_pose() -> None:
    assert wants_observation_move(failure("4.44"))
    for problem in ("4.30", "4.7", "verification", "planner", "4.46"):
        assert not wants_observation_move(failure(problem)), problem
    assert not wants_observation_move(launch_recorded.plan())


def test_the_observation_move_record() -> None:
    rec = observation_move_record("planner: outside", move_reply(3.5, 2.0).segments)
    assert rec["reason"] == "planner: outside"
    assert rec["t_start"] == pytest.approx(3.5) and rec["duration"] == pytest.approx(2.0)
    assert rec["q_goal_deg"] == pytest.approx(np.rad2deg(OBSERVATION_POSE).tolist())


def test_plan_refusal() -> None:
    plan = launch_recorded.plan()
    assert plan_refusal(plan, PLAN_START - 0.1) is None
    assert plan_refusal(plan, PLAN_START) is None  # arriving at its start is in time
    late = plan_refusal(plan, PLAN_START + 0.1)
    assert late is not None and "raise --plan-lead" in late and "3.32 s" in late
    assert plan_refusal(failure("4.30", "QP infeasible"), 0.0) == (
        "planner failed at (4.30): QP infeasible")


def test_checked_plan_raises_for_a_late_or_failed_plan() -> None:
    plan, H = launch_recorded.plan(), launch_recorded.H_est()
    got, H_got = checked_plan(plan, H, PLAN_START, observer(1.0, OBSERVATION_POSE, None))
    assert got is plan and H_got is H
    with pytest.raises(LaunchError, match="after its start"):
        checked_plan(plan, H, PLAN_START, observer(3.5, OBSERVATION_POSE, None))
    with pytest.raises(LaunchError, match=r"planner failed at \(4.44\)"):
        checked_plan(failure("4.44"), H, 0.0, observer(1.0, OBSERVATION_POSE, None))


# ---------------------------------------------------- observe_and_plan on a fake bus
def test_a_plan_from_the_start_pose_needs_no_move() -> None:
    obs = observer(0.5, OBSERVATION_POSE, 0.4)
    bus = ScriptedBus(obs, [launch_recorded.plan()])
    plan, H_est, result = run(obs, bus)
    assert bus.keys() == [PLAN_KEY] and "observation_move" not in result
    assert plan.segments[0].t_start == pytest.approx(PLAN_START)
    req = bus.queries[0][1]
    assert req.t_start == pytest.approx(3.5) and req.options.start_state == "a"
    assert H_est[:3, 3] == pytest.approx(list(req.pose_obj_in_base.position))
    assert result["offline_plan_wall_s"] >= 0.0


def test_object_outside_the_image_moves_to_the_observation_pose_and_replans() -> None:
    obs = observer(0.5, SCENARIO.q0_b, 0.4)
    bus = ScriptedBus(obs, [failure("4.44", "object outside the image at k = 0"),
                            launch_recorded.plan()], move=move_reply(1.0, 1.0))
    plan, _, result = run(obs, bus, q0="b")
    assert bus.keys() == [PLAN_KEY, MOVE_KEY, PLAN_KEY]
    move = bus.queries[1][1]
    assert np.asarray(move.q_goal) == pytest.approx(OBSERVATION_POSE)
    assert np.asarray(move.q0) == pytest.approx(SCENARIO.q0_b)
    # the second plan starts from where the move ended
    assert np.asarray(bus.queries[2][1].q0) == pytest.approx(OBSERVATION_POSE)
    assert result["observation_move"]["reason"] == (
        "planner: object outside the image at k = 0")
    assert result["observation_move"]["duration"] == pytest.approx(1.0)
    assert plan.ok


def test_no_estimate_in_the_look_window_moves_first() -> None:
    obs = observer(2.1, SCENARIO.q0_b, None)  # past --look-after, nothing seen
    bus = ScriptedBus(obs, [launch_recorded.plan()], move=move_reply(2.2, 0.2))
    _, _, result = run(obs, bus, q0="b")
    assert bus.keys() == [MOVE_KEY, PLAN_KEY]
    assert result["observation_move"]["reason"] == "no valid estimate within 2 s"


def test_at_the_observation_pose_it_waits_for_an_estimate_instead_of_moving() -> None:
    obs = observer(2.1, OBSERVATION_POSE, None)
    bus = ScriptedBus(obs, [launch_recorded.plan()], move=move_reply(2.2, 0.2))
    with pytest.raises(LaunchError, match="timed out .* a valid object estimate"):
        run(obs, bus)
    assert bus.keys() == []


def test_another_planner_failure_ends_the_episode_without_a_move() -> None:
    obs = observer(0.5, SCENARIO.q0_b, 0.4)
    bus = ScriptedBus(obs, [failure("4.30", "QP infeasible")], move=move_reply(1.0, 1.0))
    with pytest.raises(LaunchError, match=r"planner failed at \(4.30\): QP infeasible"):
        run(obs, bus, q0="b")
    assert bus.keys() == [PLAN_KEY]


def test_no_observation_move_fails_instead_of_moving() -> None:
    obs = observer(0.5, SCENARIO.q0_b, 0.4)
    bus = ScriptedBus(obs, [failure("4.44", "outside")], move=move_reply(1.0, 1.0))
    with pytest.raises(LaunchError, match="--no-observation-move is set"):
        run(obs, bus, q0="b", no_observation_move=True)
    assert bus.keys() == [PLAN_KEY]


def test_a_failed_observation_move_ends_the_episode() -> None:
    obs = observer(0.5, SCENARIO.q0_b, 0.4)
    bus = ScriptedBus(obs, [failure("4.44", "outside")],
                      move=failure("4.46", "joint limits"))
    with pytest.raises(LaunchError, match=r"observation move failed \(4.46\): joint limits"):
        run(obs, bus, q0="b")
