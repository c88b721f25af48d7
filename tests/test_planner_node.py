"""The planner node on the in-memory bus (the same wire format; queries answered in the
asking thread) with a mocked client peer. Over real Zenoh it runs in
tests/test_online_node.py, tests/test_online_revisions.py and tests/test_malformed.py."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.bus import BusLike, MemoryNetwork
from models.grasp_object import random_object_pose
from models.params import LIMITS, SCENARIO
from models.trajectory import Segment, Timeline
from schemas import topics
from schemas.planning import (
    MoveRequest,
    Plan,
    PlanOptions,
    PlanRequest,
    SolverStats,
    ViewRequest,
)
from schemas.robot import Clock
from schemas.types import Pose
from services.planner.messages import failure_plan
from services.planner.node import GAVE_UP, PlannerNode, cut_by_wall_clock
from services.planner.planner import OfflinePlanner
from services.planner.solver import (
    WALL_TIME_STATUS,
    NlpProblem,
    NlpSolver,
    wall_time_stops,
)


def _pose(H: np.ndarray) -> Pose:
    x, y, z, w = Rotation.from_matrix(H[:3, :3]).as_quat()
    return Pose(position=H[:3, 3].tolist(), quat_wxyz=[w, x, y, z])


class MockClient:
    """Asks for plans and records what arrives on planner/plan."""

    def __init__(self, bus: BusLike) -> None:
        self.bus = bus
        self.published: list[Plan] = []
        self.got = threading.Event()
        bus.subscribe(topics.PLAN, self._on_plan)

    def _on_plan(self, env, msg: Plan) -> None:
        self.published.append(msg)
        self.got.set()

    def ask(self, request: PlanRequest) -> Plan:
        _, reply = self.bus.query(topics.PLAN_REQUEST, request, timeout=60.0)
        return reply


@pytest.fixture
def planner(offline_planner: OfflinePlanner) -> OfflinePlanner:
    """The session's default planner (tests/conftest.py)."""
    return offline_planner


@pytest.fixture
def stack(planner: OfflinePlanner):
    net = MemoryNetwork()
    node = PlannerNode(net.bus("planner"), planner)
    client = MockClient(net.bus("client"))
    yield node, client
    node.close()


def test_plan_by_query(stack) -> None:
    """A reachable pose: four segments with knots, control points and durations."""
    node, client = stack
    req = PlanRequest(request_id="r1", q0=list(SCENARIO.q0_a),
                      pose_obj_in_base=_pose(random_object_pose(0)),
                      q_goal=list(SCENARIO.q_goal), options=PlanOptions(deadline_s=30.0))
    plan = client.ask(req)
    assert plan.ok and plan.request_id == "r1"
    assert [s.name for s in plan.segments] == ["approach", "grasp", "retreat", "fingers"]
    assert {s.problem for s in plan.solver_stats} == {"4.7", "4.17", "4.19", "4.30", "4.44",
                                                      "4.46"}
    assert all(s.success for s in plan.solver_stats)
    assert plan.margins["torque"] > 0 and plan.margins["velocity"] > 0
    robot = [s for s in plan.segments if s.name != "fingers"]
    traj = Timeline([Segment.from_message(s) for s in robot])
    T = traj.t_end
    assert T == pytest.approx(sum(s.duration for s in robot))
    assert np.allclose(traj.evaluate(0.0)[0], SCENARIO.q0_a, atol=1e-9)
    assert np.allclose(traj.evaluate(T)[0], SCENARIO.q_goal, atol=1e-9)
    assert client.got.wait(5.0)
    assert client.published[-1].revision == plan.revision
    assert node.counters["wall_clock_limits"] == 0  # no budget shaped it


def test_unreachable_pose_gives_a_typed_failure(stack) -> None:
    node, client = stack
    H = np.eye(4)
    H[:3, :3] = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    H[:3, 3] = [1.6, 0.0, 0.2]
    plan = client.ask(PlanRequest(request_id="far", q0=list(SCENARIO.q0_a),
                                  pose_obj_in_base=_pose(H)))
    assert not plan.ok and plan.segments == []
    assert plan.failure.problem in ("4.30", "4.44") and plan.failure.reason
    assert node.counters["failures"] == 1


def test_bad_start_state_gives_a_typed_failure(stack) -> None:
    _, client = stack
    q0 = np.asarray(LIMITS.q_max) * 1.1
    plan = client.ask(PlanRequest(request_id="bad", q0=q0.tolist(),
                                  pose_obj_in_base=_pose(random_object_pose(1))))
    assert not plan.ok and plan.failure.problem == "request"


def test_deadline_is_honoured(stack) -> None:
    """A tiny deadline: a typed 'deadline' failure, quickly, counted as a reply that a
    wall-clock budget shaped (a loss of the deterministic lockstep)."""
    node, client = stack
    t0 = time.perf_counter()
    plan = client.ask(PlanRequest(request_id="late", q0=list(SCENARIO.q0_a),
                                  pose_obj_in_base=_pose(random_object_pose(2)),
                                  options=PlanOptions(deadline_s=1e-6)))
    assert not plan.ok and plan.failure.reason == "deadline"
    assert time.perf_counter() - t0 < 10.0
    assert node.counters["wall_clock_limits"] == 1


def test_an_ipopt_run_stopped_by_its_wall_time_is_counted_in_its_thread() -> None:
    """A solve that stops at max_wall_time counts in the thread that ran it (so the node
    tells a reply it shaped even when a retry then succeeded), not in another."""
    import casadi as ca

    w, p = ca.SX.sym("w", 30), ca.SX.sym("p", 1)
    nlp = NlpProblem("test", w, p, ca.sumsqr(w - p) + ca.sumsqr(ca.sin(3 * w)), ca.SX(0, 1),
                     np.zeros(0), np.zeros(0), -np.ones(30) * 5, np.ones(30) * 5)
    tight = NlpSolver(nlp, {"max_wall_time": 1e-9})
    before = wall_time_stops()
    assert tight.solve(np.ones(1), np.zeros(30)).status == WALL_TIME_STATUS
    assert wall_time_stops() == before + 1
    other: list[int] = []
    thread = threading.Thread(target=lambda: other.append(wall_time_stops()))
    thread.start()
    thread.join()
    assert other == [0]
    assert NlpSolver(nlp).solve(np.ones(1), np.zeros(30)).success
    assert wall_time_stops() == before + 1


def test_every_wall_clock_budget_is_told_from_a_plain_reply() -> None:
    def stats(status: str) -> SolverStats:
        return SolverStats(problem="4.30", success=False, status=status, iterations=3,
                           build_time_s=0.0, solve_time_s=10.0)

    assert cut_by_wall_clock(failure_plan("r", 1, "4.30", "x", [stats(WALL_TIME_STATUS)]))
    assert cut_by_wall_clock(failure_plan("r", 1, "planner", "deadline"))
    assert cut_by_wall_clock(failure_plan("r", 1, "view", f"no view ({GAVE_UP} 30 s)"))
    assert not cut_by_wall_clock(failure_plan("r", 1, "4.30", "x",
                                              [stats("Infeasible_Problem_Detected")]))
    assert not cut_by_wall_clock(Plan(revision=1, request_id="r", segments=[],
                                      solver_stats=[stats("Solve_Succeeded")]))


def test_move_to_the_observation_pose(stack) -> None:
    """The observation move (6.1b) -> (6.1a): one rest-to-rest segment from q0 to q_goal,
    published to the controller, within the joint and velocity limits of Table A.8."""
    node, client = stack
    _, move = client.bus.query(topics.MOVE_REQUEST, MoveRequest(
        request_id="look", q0=list(SCENARIO.q0_b), q_goal=list(SCENARIO.q0_a), t_start=2.0),
        timeout=30.0)
    assert move.ok and [s.name for s in move.segments] == ["retreat"]
    assert move.solver_stats[0].problem == "4.46" and move.solver_stats[0].success
    traj = Timeline([Segment.from_message(s) for s in move.segments])
    assert traj.t_start == pytest.approx(2.0)
    start, end = traj.evaluate(traj.t_start), traj.evaluate(traj.t_end)
    assert np.allclose(start[0], SCENARIO.q0_b, atol=1e-9)
    assert np.allclose(end[0], SCENARIO.q0_a, atol=1e-9)
    assert np.allclose(start[1], 0.0, atol=1e-9) and np.allclose(end[1], 0.0, atol=1e-9)
    ts = np.linspace(traj.t_start, traj.t_end, 400)
    q = np.array([traj.evaluate(t)[0] for t in ts])
    qd = np.array([traj.evaluate(t)[1] for t in ts])
    assert np.all(np.abs(q) <= np.asarray(LIMITS.q_max) + 1e-6)
    assert np.all(np.abs(qd) <= np.asarray(LIMITS.qd_max) * 1.01)
    assert client.got.wait(5.0) and client.published[-1].revision == move.revision
    assert node.counters["moves"] == 1


def test_move_outside_the_joint_limits_is_refused(stack) -> None:
    _, client = stack
    _, move = client.bus.query(topics.MOVE_REQUEST, MoveRequest(
        request_id="bad", q0=list(SCENARIO.q0_b),
        q_goal=(np.asarray(LIMITS.q_max) * 1.1).tolist()), timeout=30.0)
    assert not move.ok and move.failure.problem == "request"


def test_a_view_for_a_rough_pose_and_the_move_there(stack) -> None:
    """Issue 14: a view request with a rough pose gets the view of the view planner and
    the (4.46) move to it, published; the move ends at the view's joints at rest, and at
    every sample the point looked at stays in the image. No pose: the search's view."""
    node, client = stack
    H_ob = random_object_pose(4)
    _, reply = client.bus.query(topics.VIEW_REQUEST, ViewRequest(
        request_id="look", q0=list(SCENARIO.q0_b), t_start=2.0, pose_obj_in_base=_pose(H_ob),
        rough=True, reason="one marker"), timeout=60.0)
    assert reply.plan.ok and reply.view is not None and reply.view.source == "pose"
    assert reply.view.markers_expected == [1, 2, 3]
    traj = Timeline([Segment.from_message(s) for s in reply.plan.segments])
    assert traj.t_start == pytest.approx(2.0)
    end = traj.evaluate(traj.t_end)
    np.testing.assert_allclose(end[0], reply.view.q_goal, atol=1e-9)
    np.testing.assert_allclose(end[1], 0.0, atol=1e-9)
    path = np.array([traj.evaluate(t)[0] for t in np.linspace(traj.t_start, traj.t_end, 60)])
    assert node.views.keeps_in_view(path, np.asarray(reply.view.target_in_base))
    assert node.views.seen_markers(node.views.robot.fk(end[0], "camera"), H_ob) == (1, 2, 3)
    assert client.got.wait(5.0) and client.published[-1].revision == reply.plan.revision
    _, search = client.bus.query(topics.VIEW_REQUEST, ViewRequest(
        request_id="search", q0=list(SCENARIO.q0_b), q_taken=[list(SCENARIO.q0_b)]),
        timeout=60.0)
    assert search.plan.ok and search.view.source == "search" and search.view.covers > 0
    assert node.counters["views"] == 2


def test_no_view_is_a_typed_failure(stack) -> None:
    """An object out of reach: problem "view", no view, nothing published."""
    node, client = stack
    H = random_object_pose(0)
    H[:3, 3] = (3.0, 0.0, 0.2)
    _, reply = client.bus.query(topics.VIEW_REQUEST, ViewRequest(
        request_id="far", q0=list(SCENARIO.q0_a), pose_obj_in_base=_pose(H)), timeout=60.0)
    assert not reply.plan.ok and reply.plan.failure.problem == "view" and reply.view is None
    assert node.counters["view_failures"] == 1 and not client.published


def test_a_late_plan_starts_after_the_newest_sim_time(stack) -> None:
    """Solving took longer than the requester allowed: the plan (from rest) starts
    START_MARGIN_S after the newest sim time the planner has seen, never in the past;
    after an episode reset (time back at 0) the requested start is kept."""
    node, client = stack
    from services.planner.node import START_MARGIN_S

    clock = client.bus.publisher(topics.CLOCK)
    clock.put(Clock(t=10.0, step=10000, mode="lockstep"), stamp=10.0)  # sim time from the clock
    assert node.start_time(4.0) == pytest.approx(10.0 + START_MARGIN_S)
    assert node.start_time(12.0) == pytest.approx(12.0)
    clock.put(Clock(t=0.2, step=200, mode="lockstep"), stamp=0.2)  # a new episode
    assert node.start_time(3.0) == pytest.approx(3.0)


def test_a_replan_that_would_start_late_is_refused_and_not_published(stack) -> None:
    """A re-plan (``latest_start_s``, launcher.replan) that could only start after its
    latest start is a typed failure ("late"), counted, and never reaches the controller,
    which keeps the plan it has; in time, it is published as any plan."""
    node, client = stack
    clock = client.bus.publisher(topics.CLOCK)
    clock.put(Clock(t=10.0, step=10000, mode="lockstep"), stamp=10.0)
    H = _pose(random_object_pose(0))
    late = client.ask(PlanRequest(request_id="re1", q0=list(SCENARIO.q0_a),
                                  pose_obj_in_base=H, t_start=4.0,
                                  options=PlanOptions(latest_start_s=4.0)))
    assert not late.ok and late.failure.problem == "late"
    assert node.counters["replans_late"] == 1 and not client.published
    ok = client.ask(PlanRequest(request_id="re2", q0=list(SCENARIO.q0_a),
                                pose_obj_in_base=H, t_start=20.0,
                                options=PlanOptions(latest_start_s=20.0)))
    assert ok.ok and ok.segments[0].t_start == pytest.approx(20.0)
    assert client.got.wait(5.0) and client.published[-1].revision == ok.revision


def test_funnel_surface_passes_through_the_grasp_point_and_opens_upwards() -> None:
    """(4.38)-(4.40): f_G(0, 0) = 0, so the grid's middle line passes through g; far
    from the axis the surface reaches z_G along R_g^g's z axis."""
    from services.planner.config import PlannerConfig
    from services.planner.grasp import rot_x
    from services.planner.node import funnel_surface_in_base

    cfg = PlannerConfig()
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    g = np.array([0.6, 0.1, 0.2])
    lines = funnel_surface_in_base(R, g, cfg, half_width=0.6, n=13)
    mid = lines[6]  # x = 0, y along the line
    assert np.min(np.linalg.norm(mid - g, axis=1)) < 0.02
    R_gg = R @ rot_x(np.pi) @ np.diag([-1.0, -1.0, 1.0])
    local = (R_gg.T @ (lines[0] - g).T).T  # x = -0.6: z ~ z_G everywhere
    assert np.allclose(local[:, 2], cfg.funnel_height, atol=1e-3)
    assert np.allclose(local[:, 0], -0.6)


def test_a_move_without_an_object_may_go_down_and_be_short(planner) -> None:
    """plan_move drops the lift (4.45) and the retreat's 4 s: (6.1a) to a view of (6.3)
    seed 12 lowers the hand (measured: the retreat problem as built hit its wall time in
    every attempt), solves, and takes less than 4 s; it starts and ends at rest."""
    from models.robot import Robot
    from services.planner.planner import MOVE_T_MIN

    q0 = np.asarray(SCENARIO.q0_a)
    q_goal = np.array([-0.48, 0.51, 0.41, -0.62, 0.39, 1.86, 0.26])  # the view of seed 12
    res, spline, T = planner.plan_move(q0, q_goal)
    assert res.success and spline is not None
    assert MOVE_T_MIN <= T < 4.0
    robot = Robot()
    s = np.linspace(*spline.domain, 50)
    z = [robot.fk(q, "hand")[2, 3] for q in spline.evaluate(s)[:, :7]]
    assert z[-1] < z[0] - 0.05  # the hand went down
    np.testing.assert_allclose(spline.evaluate(s[[0, -1]])[:, 7:14], 0.0, atol=1e-6)
