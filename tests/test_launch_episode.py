"""The episode's decisions (launcher.episode) without processes: whether to look again
from another view (issue 14), what is asked and recorded of each view, and whether a
plan reply can be executed; observe_and_plan end to end against a scripted planner on a
fake bus."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.convert import matrix_from_pose, pose_from_matrix  # noqa: E402
from launcher.episode import (  # noqa: E402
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
from schemas.planning import ObservationView, Plan, PlanFailure, ViewReply  # noqa: E402
from schemas.robot import JointState  # noqa: E402
from tests.fixtures import launch_recorded  # noqa: E402

PLAN_START = 3.222  # [s sim] the recorded plan's first segment


def failure(problem: str, reason: str = "infeasible") -> Plan:
    """A planner's typed failure reply."""
    return Plan(revision=0, request_id="r", segments=[],
                failure=PlanFailure(problem=problem, reason=reason))


OBSERVATION_Q = np.asarray(SCENARIO.q0_a)  # [rad] the scripted views' joints


def move_reply(t_start: float, duration: float) -> Plan:
    """A (4.46) move reply with one segment over [t_start, t_start + duration] [s sim]."""
    seg = launch_recorded.plan().segments[0].model_copy(
        update={"t_start": t_start, "duration": duration})
    return Plan(revision=1, request_id="r-view", segments=[seg])


def view_reply(t_start: float, duration: float, source: str = "pose") -> ViewReply:
    """The planner's view reply: the move and the view (joints OBSERVATION_Q)."""
    return ViewReply(plan=move_reply(t_start, duration), view=ObservationView(
        q_goal=OBSERVATION_Q.tolist(), pose_cam_in_base=pose_from_matrix(np.eye(4)),
        target_in_base=[0.7, 0.0, 0.25], source=source, markers_expected=[1, 2, 3],
        translation_std=0.001, rotation_std=0.01, move_time_bound_s=duration,
        distance_m=0.55, elevation_deg=65.0, azimuth_deg=-20.0, roll_deg=0.0))


def joint_state(q) -> JointState:
    zero = [0.0] * 7
    return JointState(q=[float(v) for v in q], qd=zero, tau_measured=zero, q_h=zero,
                      qd_h=zero)


def _recorded_pose():
    return launch_recorded.observer().first_truth.pose_obj_in_base


def _rough_pose():
    """A rough pose 3 cm off the recorded one (so a test can tell them apart)."""
    H = matrix_from_pose(_recorded_pose())
    H[0, 3] += 0.03
    return pose_from_matrix(H)


def observer(t: float, q, estimate_stamp: float | None, rough: bool = False) -> Observer:
    """An Observer at sim time ``t`` [s] with joints ``q`` and, unless None, an estimate
    stamped ``estimate_stamp`` (its image too): valid (the recorded object pose), or
    rough (invalid, 3 cm off)."""
    obs = Observer()
    obs.state = (t, joint_state(q))
    if estimate_stamp is not None:
        obs.estimate = (estimate_stamp, not rough, SimpleNamespace(
            pose_obj_in_base=_rough_pose() if rough else _recorded_pose(), rough=rough,
            measurement_stamp=estimate_stamp))
    return obs


class ScriptedBus:
    """Answers the plan queries from ``plans`` in turn and the view queries with
    ``view``; a move 'executes' at once: the arm is at the view's joints after the
    move's end and, with ``sees``, the estimator has a newer valid estimate."""

    def __init__(self, obs: Observer, plans: list[Plan], view: ViewReply | None = None,
                 settle: float = 0.5, sees: bool = True) -> None:
        self.obs, self.plans, self.view, self.settle = obs, list(plans), view, settle
        self.sees = sees
        self.queries: list[tuple[str, object]] = []

    def query(self, spec, request, timeout: float | None = None):
        self.queries.append((spec.key, request))
        if spec is topics.PLAN_REQUEST:
            return None, self.plans.pop(0)
        assert spec is topics.VIEW_REQUEST and self.view is not None
        if self.view.plan.ok:
            t = segments_span(self.view.plan.segments)[1] + self.settle + 0.01
            self.obs.state = (t, joint_state(self.view.view.q_goal))
            if self.sees:
                self.obs.estimate = (t + 0.01, True, SimpleNamespace(
                    pose_obj_in_base=_recorded_pose(), rough=False, measurement_stamp=t))
        return None, self.view

    def keys(self) -> list[str]:
        return [k for k, _ in self.queries]


def args(**changes: object) -> argparse.Namespace:
    base = dict(q0="a", plan_lead=3.0, plan_timeout=1.0, observe_timeout=0.3,
                execute_timeout=0.5, look_after=2.0, no_observation_move=False, settle=0.5,
                max_views=3)
    return argparse.Namespace(**{**base, **changes})


def run(obs: Observer, bus: ScriptedBus, **changes: object):
    result: dict = {}
    plan, H_est = observe_and_plan(bus, obs, args(**changes), "run-x", result, lambda: None)
    return plan, H_est, result


PLAN_KEY, VIEW_KEY = topics.PLAN_REQUEST.key, topics.VIEW_REQUEST.key


# ------------------------------------------------------------------ pure decisions
def test_segments_span_covers_every_segment() -> None:
    span = segments_span(launch_recorded.plan().segments)
    assert span == pytest.approx((PLAN_START, PLAN_START + 8.5), abs=1e-6)


def test_only_an_object_outside_the_image_asks_for_the_observation_pose() -> None:
    assert wants_observation_move(failure("4.44"))
    for problem in ("4.30", "4.7", "verification", "planner", "4.46"):
        assert not wants_observation_move(failure(problem)), problem
    assert not wants_observation_move(launch_recorded.plan())


def test_the_observation_move_record() -> None:
    rec = observation_move_record("planner: outside", view_reply(3.5, 2.0))
    assert rec["reason"] == "planner: outside" and rec["source"] == "pose"
    assert rec["t_start"] == pytest.approx(3.5) and rec["duration"] == pytest.approx(2.0)
    assert rec["q_goal_deg"] == pytest.approx(np.rad2deg(OBSERVATION_Q).tolist())
    assert rec["target_m"] == [0.7, 0.0, 0.25] and rec["markers_expected"] == [1, 2, 3]
    assert rec["translation_std_mm"] == pytest.approx(1.0)
    assert rec["elevation_deg"] == 65.0 and rec["azimuth_deg"] == -20.0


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
    got, H_got = checked_plan(plan, H, PLAN_START, observer(1.0, OBSERVATION_Q, None))
    assert got is plan and H_got is H
    with pytest.raises(LaunchError, match="after its start"):
        checked_plan(plan, H, PLAN_START, observer(3.5, OBSERVATION_Q, None))
    with pytest.raises(LaunchError, match=r"planner failed at \(4.44\)"):
        checked_plan(failure("4.44"), H, 0.0, observer(1.0, OBSERVATION_Q, None))


# ---------------------------------------------------- observe_and_plan on a fake bus
class TickingObserver(Observer):
    """Sim time advances by 0.5 s at every look at the clock (a sim that runs on)."""

    def sim_time(self) -> float:
        with self.lock:
            t, state = self.state
            self.state = (t + 0.5, state)
            return t


def test_a_plan_from_the_start_pose_needs_no_move() -> None:
    obs = observer(0.5, SCENARIO.q0_a, 0.4)
    bus = ScriptedBus(obs, [launch_recorded.plan()])
    plan, H_est, result = run(obs, bus)
    assert bus.keys() == [PLAN_KEY] and result["observation_moves"] == []
    assert plan.segments[0].t_start == pytest.approx(PLAN_START)
    req = bus.queries[0][1]
    assert req.t_start == pytest.approx(3.5) and req.options.start_state == "a"
    assert H_est[:3, 3] == pytest.approx(list(req.pose_obj_in_base.position))
    assert result["offline_plan_wall_s"] >= 0.0


def test_object_outside_the_image_looks_from_a_view_of_the_estimate_and_replans() -> None:
    obs = observer(0.5, SCENARIO.q0_b, 0.4)
    bus = ScriptedBus(obs, [failure("4.44", "object outside the image at k = 0"),
                            launch_recorded.plan()], view=view_reply(1.0, 1.0))
    plan, _, result = run(obs, bus, q0="b")
    assert bus.keys() == [PLAN_KEY, VIEW_KEY, PLAN_KEY]
    view = bus.queries[1][1]
    assert np.asarray(view.q0) == pytest.approx(SCENARIO.q0_b)
    assert not view.rough and view.pose_obj_in_base is not None
    np.testing.assert_allclose(matrix_from_pose(view.pose_obj_in_base),
                               matrix_from_pose(_recorded_pose()), atol=1e-12)
    assert view.t_start == pytest.approx(3.5) and len(view.q_taken) == 1
    # the second plan starts from where the move ended
    assert np.asarray(bus.queries[2][1].q0) == pytest.approx(OBSERVATION_Q)
    [move] = result["observation_moves"]
    assert move["reason"] == "planner: object outside the image at k = 0"
    assert move["duration"] == pytest.approx(1.0)
    assert plan.ok


def test_no_markers_in_the_look_window_searches() -> None:
    obs = observer(2.1, SCENARIO.q0_b, None)  # past --look-after, nothing seen
    bus = ScriptedBus(obs, [launch_recorded.plan()], view=view_reply(2.2, 0.2, "search"))
    _, _, result = run(obs, bus, q0="b")
    assert bus.keys() == [VIEW_KEY, PLAN_KEY]
    view = bus.queries[0][1]
    assert view.pose_obj_in_base is None
    np.testing.assert_allclose(view.q_taken, [SCENARIO.q0_b])
    assert result["observation_moves"][0]["reason"] == "no valid estimate within 2 s, no markers"
    assert result["observation_moves"][0]["source"] == "search"


def test_a_rough_pose_is_looked_at_never_planned_for() -> None:
    """Only a rough (invalid) estimate in the look window: a view of the rough pose, no
    plan request for it."""
    obs = observer(2.1, SCENARIO.q0_b, 2.05, rough=True)
    bus = ScriptedBus(obs, [launch_recorded.plan()], view=view_reply(2.2, 0.2))
    _, _, result = run(obs, bus, q0="b")
    assert bus.keys() == [VIEW_KEY, PLAN_KEY]
    view = bus.queries[0][1]
    assert view.rough
    np.testing.assert_allclose(matrix_from_pose(view.pose_obj_in_base),
                               matrix_from_pose(_rough_pose()), atol=1e-12)
    assert result["observation_moves"][0]["reason"] == (
        "no valid estimate within 2 s, a rough pose")
    # the plan is asked for the valid estimate of the view, not the rough pose
    plan_req = bus.queries[1][1]
    np.testing.assert_allclose(matrix_from_pose(plan_req.pose_obj_in_base),
                               matrix_from_pose(_recorded_pose()), atol=1e-12)


def test_a_rough_pose_already_looked_at_leads_to_the_search() -> None:
    """A view of the rough pose that then sees nothing: the estimator still repeats the
    old rough pose (its image before the view), so the next view is the search's."""
    obs = TickingObserver()
    obs.state = (2.1, joint_state(SCENARIO.q0_b))
    obs.estimate = (2.05, False, SimpleNamespace(pose_obj_in_base=_rough_pose(), rough=True,
                                                 measurement_stamp=2.0))
    bus = ScriptedBus(obs, [], view=view_reply(2.2, 0.2), sees=False)
    with pytest.raises(LaunchError, match="object not found after 2 observation views"):
        observe_and_plan(bus, obs, args(q0="b", max_views=2), "run-x", {}, lambda: None)
    first, second = (r for _, r in bus.queries)
    assert first.rough and first.pose_obj_in_base is not None
    assert second.pose_obj_in_base is None and not second.rough  # the search


def test_the_object_not_found_after_max_views() -> None:
    """Views that never give an estimate: after --max-views moves a clear failure, the
    moves recorded; every request lists the views taken so far."""
    obs = TickingObserver()
    obs.state = (2.1, joint_state(SCENARIO.q0_b))
    bus = ScriptedBus(obs, [], view=view_reply(2.2, 0.2, "search"), sees=False)
    result: dict = {}
    with pytest.raises(LaunchError, match="object not found after 2 observation views"):
        observe_and_plan(bus, obs, args(q0="b", max_views=2), "run-x", result, lambda: None)
    assert bus.keys() == [VIEW_KEY, VIEW_KEY]
    assert [len(r.q_taken) for _, r in bus.queries] == [1, 2]
    assert len(result["observation_moves"]) == 2


def test_another_planner_failure_ends_the_episode_without_a_move() -> None:
    obs = observer(0.5, SCENARIO.q0_b, 0.4)
    bus = ScriptedBus(obs, [failure("4.30", "QP infeasible")], view=view_reply(1.0, 1.0))
    with pytest.raises(LaunchError, match=r"planner failed at \(4.30\): QP infeasible"):
        run(obs, bus, q0="b")
    assert bus.keys() == [PLAN_KEY]


def test_no_observation_move_fails_instead_of_moving() -> None:
    obs = observer(0.5, SCENARIO.q0_b, 0.4)
    bus = ScriptedBus(obs, [failure("4.44", "outside")], view=view_reply(1.0, 1.0))
    with pytest.raises(LaunchError, match="--no-observation-move is set"):
        run(obs, bus, q0="b", no_observation_move=True)
    assert bus.keys() == [PLAN_KEY]


def test_no_view_ends_the_episode() -> None:
    obs = observer(0.5, SCENARIO.q0_b, 0.4)
    bus = ScriptedBus(obs, [failure("4.44", "outside")],
                      view=ViewReply(plan=failure("view", "no view sees 3 markers")))
    with pytest.raises(LaunchError, match=r"no observation view \(view\): no view sees"):
        run(obs, bus, q0="b")
