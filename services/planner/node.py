"""The planner node: serves the ``planner/plan_request`` queryable (schemas.topics.PLAN_REQUEST).

Request: ``PlanRequest`` (start state q0, optional goal q_goal, object pose estimate,
options incl. a deadline). Reply: a ``Plan`` with four B-spline segments, or the same
type with ``failure = PlanFailure(problem, reason, solver_stats)`` and no segments.
Successful plans are also published on ``planner/plan``. The solvers are built once
at start-up (several seconds), never per request. With ``online=True`` (default) the
online update loop of Sec. 4.5 (``services.planner.online_node``) then streams
``TrajectoryUpdate``s on ``planner/update`` for the newest plan; its counters are in
the heartbeat. Sim time (when a late plan can start) comes from ``sim/clock``.
In the deterministic lockstep (``sync``, issue 19, :mod:`common.sync`) a plan starts
at the requested time (the sim waits for it), is published stamped with the request's
stamp (the sim time the launcher decided on), and the online loop, which then also
publishes the planner's progress, runs even when it was not asked for (disabled).

The heartbeat also carries the decode counters of each subscribed key
(:func:`common.node.subscription_counters` with the prefixes ``clock_`` and, with the
online loop, ``object_pose_`` and ``revision_ack_``: ``..._received``,
``..._decode_errors``, ``..._decode_errors_<reason>``, ``..._gaps``,
``..._callback_errors``) and the refused requests of each queryable
(``plan_request_errors``, ``move_request_errors``, ``view_request_errors``:
undecodable or failed).

``planner/view_request`` (issue 14): a ``ViewRequest`` gets the observation view of
``services.planner.viewpoint`` (for the object's pose, or the next view of the search
over the (6.3) region) and the (4.46) move there, published like a move. For a pose,
the point looked at, once in the image, must stay there at every later sample of the
move (the rough estimate stays in view), and for any view the hand stays clear above
it (``ViewPlanner.clear_of_target``); else the next quickest view is tried (up to
``VIEW_CANDIDATES``, within ``VIEW_SOLVE_BUDGET_S``). The move is published only with a
complete reply. The reply is a ``ViewReply``: the move and the view, or a typed
failure (problem ``"view"``: no view passes; ``"4.46"``: no move to one).

``planner/study_request`` (issue 16): a ``StudyRequest`` gets one pose of the offline
Monte-Carlo study (``services.planner.study``: the printed pass, the single pass and
the retries of a variant, their planners built at the first request that needs them),
so that a pool of planner services answers ``bench.offline_planning --workers N``.
"""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import rerun as rr

from common.bus import BusLike, Subscription
from common.faults import Fault
from common.node import Heartbeat, WaitingNode, subscription_counters
from common.recording import Recorder
from common.sync import SyncConfig
from models.params import CAMERA, LIMITS, SCENARIO
from models.trajectory import Segment
from schemas import topics
from schemas.envelope import Envelope
from schemas.planning import (
    MoveRequest,
    Plan,
    PlanRequest,
    StudyReply,
    StudyRequest,
    ViewReply,
    ViewRequest,
)
from schemas.robot import Clock
from schemas.system import Status
from services.planner.config import PlannerConfig
from services.planner.grasp import rot_x
from services.planner.messages import (
    failure_plan,
    outcome_to_plan,
    pose_to_matrix,
    solver_stats_of,
    view_message,
)
from services.planner.moving import MovingTarget, plan_for_moving_target, velocity_at
from services.planner.online_node import OnlineUpdateLoop
from services.planner.planner import OfflinePlanner
from services.planner.solver import WALL_TIME_STATUS, wall_time_stops
from services.planner.study import StudyPlanners
from services.planner.viewpoint import ViewError, ViewPlanner

__all__ = ["DEFAULT_DEADLINE_S", "START_MARGIN_S", "PlannerNode", "funnel_surface_in_base",
           "outside_joint_limits"]

log = logging.getLogger(__name__)
DEFAULT_DEADLINE_S = 30.0  # [s] when the request gives none (query timeout: 60 s)
START_MARGIN_S = 0.5  # [s sim] a late plan starts this long after the newest sim time seen
VIEW_CANDIDATES = 5  # views tried, quickest first, until a move keeps the object in view
#: [s wall] move solves of one view request stop after this (query timeout: 60 s)
VIEW_SOLVE_BUDGET_S = 30.0
GAVE_UP = "gave up after"  # in a view failure's reason when VIEW_SOLVE_BUDGET_S ran out


class PlannerNode(WaitingNode):
    """Answers plan requests with ``OfflinePlanner``; one request at a time.

    ``faults`` (the planner's injected kinds) and ``recorder`` (the funnel of each plan,
    the curves of each online update) are handed to the online loop."""

    def __init__(self, bus: BusLike, planner: OfflinePlanner | None = None,
                 online: bool = True, recorder: Recorder | None = None,
                 faults: list[Fault] | None = None, status_period: float = 0.5,
                 sync: SyncConfig | None = None) -> None:
        super().__init__()
        self.sync = sync or SyncConfig()
        self.bus = bus
        self.recorder = recorder if recorder is not None and recorder.enabled else None
        self.planner = planner or OfflinePlanner(PlannerConfig())
        self.revision = 0
        self.counters = {"requests": 0, "plans": 0, "failures": 0, "moves": 0,
                         "move_failures": 0, "views": 0, "view_failures": 0,
                         "view_moves_refused": 0, "wall_clock_limits": 0,
                         "study_poses": 0, "study_errors": 0, "replans_late": 0}
        if self.planner.config.moving_target:  # plans run for moving objects (issue 17)
            self.counters["moving_plans"] = 0
        self.views = ViewPlanner(CAMERA)
        self._lock = threading.Lock()
        self._rev_lock = threading.Lock()
        self.online = (OnlineUpdateLoop(bus, self._next_revision, faults=faults,
                                        recorder=self.recorder,
                                        publish_plan=self._publish_plan, enabled=online,
                                        sync=self.sync,
                                        moving=self.planner.config.moving_target)
                       if online or self.sync.enabled else None)
        self._pub = bus.publisher(topics.PLAN)
        self._sim_time = -np.inf  # [s] the newest sim time of the clock topic
        self._episode = 0  # the sim's episode of the newest clock
        self.heartbeat = Heartbeat(bus, "planner", self.status,
                                   lambda: max(self._sim_time, 0.0), status_period)
        self._sub_clock = bus.subscribe(topics.CLOCK, self._on_clock)
        self._qbl = bus.queryable(topics.PLAN_REQUEST, self._budgeted(self.handle))
        self._qbl_move = bus.queryable(topics.MOVE_REQUEST, self._budgeted(self.handle_move))
        self._qbl_view = bus.queryable(topics.VIEW_REQUEST, self._budgeted(self.handle_view))
        self._study = StudyPlanners(self.planner)  # the study's other planners: on first use
        self._qbl_study = bus.queryable(topics.STUDY_REQUEST, self.handle_study)
        self.heartbeat.start()  # the node is up only once its solvers exist

    def _publish_plan(self, plan: Plan, stamp: float) -> None:
        """Publish a plan to the controller (also used by the online loop's re-send)."""
        self._pub.put(plan, stamp=stamp)

    def _on_clock(self, _env: Envelope, clock: Clock) -> None:
        self._sim_time = clock.t  # [s] the newest, not the largest: a reset restarts at 0
        self._episode = clock.episode

    def start_time(self, requested: float) -> float:
        """When a plan from rest can start [s sim]: the requested time, or later when
        solving took longer than the requester allowed (the arm waits at rest at q0, so
        starting later is safe; a plan that starts in the past would be refused). In
        the deterministic lockstep the requested time: the sim waits for the plan."""
        if self.sync.enabled:
            return float(requested)
        return float(max(requested, self._sim_time + START_MARGIN_S))

    def _next_revision(self) -> int:
        """A fresh revision, shared by plans and online updates (strictly increasing)."""
        with self._rev_lock:
            self.revision += 1
            return self.revision

    def subscriptions(self) -> dict[str, Subscription]:
        """The node's subscriptions (the online loop's included), by counter prefix."""
        subs: dict[str, Subscription] = {"clock": self._sub_clock}
        if self.online is not None:
            subs.update(object_pose=self.online._sub, revision_ack=self.online._sub_ack)
        return subs

    def subscription_counters(self) -> dict[str, int]:
        """The decode counters of the subscribed keys and the refused requests of the
        queryables, as heartbeat counters (module docstring)."""
        out = {"plan_request_errors": self._qbl.errors,
               "move_request_errors": self._qbl_move.errors,
               "view_request_errors": self._qbl_view.errors,
               "study_request_errors": self._qbl_study.errors}
        for name, sub in self.subscriptions().items():
            out.update(subscription_counters(sub.counters, f"{name}_"))
        return out

    def status(self) -> Status:
        """The heartbeat: the node's and the online loop's counters, and the decode
        counters of the subscriptions and queryables."""
        busy = self._lock.locked()
        return Status(service="planner", state="ok", message="planning" if busy else "",
                      counters={**self.counters,
                                **(self.online.counters if self.online else {}),
                                **self.subscription_counters()})

    def _budgeted(self, handler):
        """``handler`` counting the replies that a wall-clock budget shaped
        (``wall_clock_limits``): the request's deadline, IPOPT's ``max_wall_time`` in
        any of its solves (a retry may succeed after one stopped), the view search's
        budget. Such a reply depends on the machine's speed, so a deterministic lockstep
        counts it as a loss (launcher.evaluation.SYNC_LOSSES). The solves run in the
        asking thread, so its own count of IPOPT stops tells them."""
        def serve(envelope: Envelope, request):
            stops = wall_time_stops()
            reply = handler(envelope, request)
            if (wall_time_stops() > stops
                    or cut_by_wall_clock(reply.plan if isinstance(reply, ViewReply) else reply)):
                with self._lock:
                    self.counters["wall_clock_limits"] += 1
            return reply
        return serve

    def handle(self, envelope: Envelope, request: PlanRequest) -> Plan:
        """Plan for one request; never raises for a bad pose or an infeasible problem."""
        with self._lock:
            self.counters["requests"] += 1
            rev = self._next_revision()
            q0 = np.asarray(request.q0, dtype=float)
            q_goal = np.asarray(request.q_goal if request.q_goal is not None
                                else SCENARIO.q_goal, dtype=float)
            bad = outside_joint_limits(q0=q0, q_goal=q_goal)
            if bad is not None:
                self.counters["failures"] += 1
                return failure_plan(request.request_id, rev, "request", bad)
            budget = request.options.deadline_s or DEFAULT_DEADLINE_S
            deadline = time.perf_counter() + budget
            H_o = pose_to_matrix(request.pose_obj_in_base)
            target = self._moving_target(request, H_o)
            t_start = self.start_time(request.t_start)
            try:
                if target is None:
                    outcome = self.planner.plan(H_o, q0=q0, q_goal=q_goal, deadline=deadline)
                else:  # the pose at the grasp time (services.planner.moving)
                    outcome, H_o, runs = plan_for_moving_target(
                        lambda H, v, t1: self.planner.plan(
                            H, q0=q0, q_goal=q_goal, deadline=deadline, object_velocity=v,
                            t1_min=t1),
                        target, t_start, self.planner.config.t1_lower())
                    self.counters["moving_plans"] += runs
            except Exception as exc:  # a bug must still produce a typed reply
                log.exception("planner raised")
                self.counters["failures"] += 1
                return failure_plan(request.request_id, rev, "planner",
                                    f"{type(exc).__name__}: {exc}")
            plan = outcome_to_plan(outcome, request.request_id, rev, t_start)
            late = late_for_replan(t_start, request.options.latest_start_s,
                                   None if self.sync.enabled else self._sim_time)
            if plan.ok and late is not None:
                self.counters["replans_late"] += 1
                plan = failure_plan(request.request_id, rev, "late", late)
            if plan.ok:
                self.counters["plans"] += 1
                self._log_funnel(outcome, plan.segments[0].t_start)
                if self.online is not None:
                    # armed before the controller has it
                    # (the episode of the launcher's decision; the clock's otherwise)
                    episode = (self.online.launcher.episode if self.sync.enabled
                               and self.online.launcher.episode >= 0 else self._episode)
                    self.online.start(plan, H_o, envelope.stamp, episode,
                                      None if target is None else velocity_at(
                                          target, t_start + float(outcome.durations[0])))
                self._pub.put(plan, stamp=envelope.stamp)
            else:
                self.counters["failures"] += 1
            return plan

    def _moving_target(self, request: PlanRequest, H_o: np.ndarray) -> MovingTarget | None:
        """The request's moving object (issue 17), None for a still one or a planner
        built for a still object (which plans for the pose as sent)."""
        if not self.planner.config.moving_target or request.obj_linear_velocity is None:
            return None
        stamp = request.pose_stamp if request.pose_stamp is not None else request.t_start
        return MovingTarget.of(H_o, request.obj_linear_velocity,
                               request.obj_angular_velocity, stamp, request.obj_turn_rate)

    def _log_funnel(self, outcome, t_start: float) -> None:
        """The Gaussian funnel (4.38)-(4.40) of the chosen grasp in the base frame, and
        the plan's verification margins, into the recording."""
        if self.recorder is None or outcome.grasp_point is None:
            return
        try:
            surface = funnel_surface_in_base(outcome.rotation_grasp, outcome.grasp_point,
                                             self.planner.config)
            self.recorder.time(t_start)
            self.recorder.log("world/plan/funnel", rr.LineStrips3D(surface), static=False)
            self.recorder.log("world/plan/grasp_point",
                              rr.Points3D([outcome.grasp_point], radii=0.004))
        except Exception:  # the recording must never spoil a plan
            log.exception("funnel logging failed")

    def handle_move(self, envelope: Envelope, request: MoveRequest) -> Plan:
        """A rest-to-rest joint move (4.46) as a one-segment plan, published to the
        controller; the online loop is stopped (there is no grasp to correct)."""
        with self._lock:
            rev = self._next_revision()
            q0, q_goal = (np.asarray(request.q0, dtype=float),
                          np.asarray(request.q_goal, dtype=float))
            bad = outside_joint_limits(q0=q0, q_goal=q_goal)
            if bad is not None:
                self.counters["move_failures"] += 1
                return failure_plan(request.request_id, rev, "request", bad)
            try:
                res, spline, T = self.planner.plan_move(q0, q_goal)
            except Exception as exc:  # a bug must still produce a typed reply
                log.exception("move planner raised")
                self.counters["move_failures"] += 1
                return failure_plan(request.request_id, rev, "planner",
                                    f"{type(exc).__name__}: {exc}")
            stats = [solver_stats_of(res, self.planner.build_time_s.get("4.46", 0.0))]
            if spline is None:
                self.counters["move_failures"] += 1
                return failure_plan(request.request_id, rev, "4.46",
                                    f"move not solved: {res.status}", stats)
            plan = Plan(revision=rev, request_id=request.request_id,
                        segments=[Segment("retreat", self.start_time(request.t_start), T,
                                          spline).to_message()],
                        solver_stats=stats)
            if self.online is not None:
                self.online.stop()
            self.counters["moves"] += 1
            self._pub.put(plan, stamp=envelope.stamp)
            return plan

    def handle_view(self, envelope: Envelope, request: ViewRequest) -> ViewReply:
        """The observation view of the request and the (4.46) move there (module
        docstring), published to the controller as a move is."""
        with self._lock:
            rev = self._next_revision()
            q0 = np.asarray(request.q0, dtype=float)

            def fail(problem: str, reason: str, stats=None) -> ViewReply:
                self.counters["view_failures"] += 1
                return ViewReply(plan=failure_plan(request.request_id, rev, problem, reason,
                                                   stats))

            bad = outside_joint_limits(q0=q0)
            if bad is not None:
                return fail("request", bad)
            try:
                if request.pose_obj_in_base is None:
                    taken = [np.asarray(q, dtype=float) for q in request.q_taken] or [q0]
                    views = [self.views.search_view(q0, taken)]
                else:
                    views = self.views.views_for_pose(
                        q0, pose_to_matrix(request.pose_obj_in_base), rough=request.rough,
                        limit=VIEW_CANDIDATES)
            except ViewError as exc:
                return fail("view", str(exc))
            except Exception as exc:  # a bug must still produce a typed reply
                log.exception("view choice raised")
                return fail("planner", f"{type(exc).__name__}: {exc}")
            stats, reason = [], "no view"
            t_give_up = time.perf_counter() + VIEW_SOLVE_BUDGET_S
            for view in views:
                if time.perf_counter() > t_give_up:
                    reason += f" ({GAVE_UP} {VIEW_SOLVE_BUDGET_S:g} s of move solves)"
                    break
                try:
                    res, spline, T = self.planner.plan_move(q0, view.q)
                    stats = [solver_stats_of(res, self.planner.build_time_s.get("4.46", 0.0))]
                    if spline is None:
                        reason = f"move not solved: {res.status}"
                        continue
                    problem = self.views.move_problem(spline, view,
                                                      request.pose_obj_in_base is not None)
                    if problem is not None:
                        self.counters["view_moves_refused"] += 1
                        reason = problem
                        continue
                    plan = Plan(revision=rev, request_id=request.request_id,
                                segments=[Segment("retreat", self.start_time(request.t_start),
                                                  T, spline).to_message()],
                                solver_stats=stats)
                    reply = ViewReply(plan=plan, view=view_message(view))
                except Exception as exc:  # a bug must still produce a typed reply
                    log.exception("view move raised")
                    return fail("planner", f"{type(exc).__name__}: {exc}")
                if self.online is not None:
                    self.online.stop()
                self.counters["views"] += 1
                log.info("view (%s, %s): %s", view.source, request.reason or "-", view.params)
                self._pub.put(plan, stamp=envelope.stamp)  # the reply is complete: publish
                self._record_view(plan.segments[0].t_start, view, request.reason)
                return reply
            return fail("4.46" if reason.startswith("move") else "view", reason, stats)

    def handle_study(self, envelope: Envelope, request: StudyRequest) -> StudyReply:
        """One pose of the offline Monte-Carlo study (``services.planner.study``, issue
        16: a pool of planner services answers ``bench.offline_planning --workers``);
        never raises: a pose that raises is an ``error`` reply."""
        with self._lock:
            try:
                if request.warm_up:
                    self._study.prepare(request.variant, request.printed,
                                        request.max_wall_time_s)
                    return StudyReply(request_id=request.request_id)
                self.counters["study_poses"] += 1
                row = self._study.row(request.seed, request.start_state, request.variant,
                                      request.printed, request.max_wall_time_s)
                return StudyReply(request_id=request.request_id, row_json=json.dumps(row))
            except Exception as exc:  # a bug must still produce a typed reply
                log.exception("study pose %d raised", request.seed)
                self.counters["study_errors"] += 1
                return StudyReply(request_id=request.request_id,
                                  error=f"{type(exc).__name__}: {exc}")

    def _record_view(self, t_start: float, view, reason: str) -> None:
        """The chosen view in the recording (issue 14): its camera pose, the point looked
        at and why, at the move's start."""
        if self.recorder is None:
            return
        try:
            n = self.counters["views"]
            self.recorder.time(t_start)
            self.recorder.transform(f"world/observation/view_{n}",
                                    view.transform_camera_to_base)
            self.recorder.log(f"world/observation/view_{n}/frame",
                              rr.Arrows3D(vectors=np.eye(3) * 0.08,
                                          colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]))
            self.recorder.log("world/observation/target",
                              rr.Points3D([view.target_in_base], radii=0.01))
            self.recorder.log("logs/planner/views", rr.TextLog(
                f"view {n} ({view.source}): {reason or '-'}; "
                + ", ".join(f"{k} {v:g}" for k, v in view.params.items())
                + f"; expects markers {list(view.markers_seen)}, move >= "
                f"{view.move_time_s:.2f} s"))
        except Exception:  # the recording must never spoil a view
            log.exception("view logging failed")

    def close(self) -> None:
        """Stop the heartbeat, the queryables and the online loop."""
        self.stop()
        self.heartbeat.stop()
        self._qbl.close()
        self._qbl_move.close()
        self._qbl_study.close()
        self._qbl_view.close()
        if self.online is not None:
            self.online.close()


def late_for_replan(t_start: float, latest_start: float | None,
                    sim_time: float | None) -> str | None:
    """Why a plan starting at ``t_start`` [s sim] misses a re-plan's ``latest_start``
    (``PlanOptions.latest_start_s``), or None. ``sim_time``: the newest sim time [s]
    when the sim runs on while the plan is solved (None in the deterministic lockstep,
    where it waits): the controller must have the plan :data:`START_MARGIN_S` before
    its start, so a solve that ended later than that is late too."""
    if latest_start is None:
        return None
    if t_start > latest_start + 1e-9:
        return f"the plan would start at {t_start:.3f} s, after {latest_start:.3f} s"
    if sim_time is not None and sim_time + START_MARGIN_S > latest_start + 1e-9:
        return (f"solved at sim time {sim_time:.3f} s, less than {START_MARGIN_S} s "
                f"before the latest start {latest_start:.3f} s")
    return None


def cut_by_wall_clock(plan: Plan) -> bool:
    """Whether a wall-clock budget shaped this plan or failure: the request's deadline
    ran out, IPOPT stopped at ``max_wall_time``, or the view search gave up."""
    if plan.failure is not None and (plan.failure.reason == "deadline"
                                     or GAVE_UP in plan.failure.reason):
        return True
    return any(s.status == WALL_TIME_STATUS for s in plan.solver_stats)


def outside_joint_limits(**joints: np.ndarray) -> str | None:
    """The reason when a named joint vector leaves the joint limits of Table A.8."""
    q_max = np.asarray(LIMITS.q_max)
    for name, q in joints.items():
        if np.any(np.abs(q) > q_max):
            return f"{name} outside the joint limits of Table A.8"
    return None


def funnel_surface_in_base(rotation_grasp: np.ndarray, grasp_point: np.ndarray,
                           config: PlannerConfig, half_width: float = 0.15,
                           n: int = 13) -> list[np.ndarray]:
    """Grid lines of the funnel surface z = f_G(x, y) = z_G (1 - exp(-1/2 (x^2/s_x^2 +
    y^2/s_y^2))) (4.38) in the grasp frame g, R_g^g from (4.40), mapped to the base frame
    as d_g + R_g^g [x, y, f_G] [m]."""
    R_gg = rotation_grasp @ rot_x(np.pi) @ np.diag([-1.0, -1.0, 1.0])  # (4.40)
    sx2, sy2 = config.funnel_sigma2
    z_top = config.funnel_height
    ticks = np.linspace(-half_width, half_width, n)
    fine = np.linspace(-half_width, half_width, 4 * n)
    lines = []
    for fixed_is_x in (True, False):
        for c in ticks:
            x, y = (np.full_like(fine, c), fine) if fixed_is_x else (fine, np.full_like(fine, c))
            z = z_top - z_top * np.exp(-0.5 * (x ** 2 / sx2 + y ** 2 / sy2))
            lines.append((R_gg @ np.vstack([x, y, z])).T + grasp_point)
    return lines
