"""The episode: reset, observe until the estimate is valid, plan (after observation
moves when needed, issue 14), and execute until the plan's end."""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable

import numpy as np

from common.bus import Bus
from common.convert import matrix_from_pose, pose_from_matrix
from launcher.errors import LaunchError
from launcher.moving_view import Looks
from launcher.observer import Observer
from launcher.plan_timing import PlanReadiness
from launcher.processes import SERVICES, track_motion
from launcher.replan import (
    REPLAN_MARGIN_S,
    check_time,
    note_replan,
    replan_block,
    replan_check,
    wants_replan_check,
)
from schemas import topics
from schemas.planning import PlanOptions, PlanRequest, ViewReply, ViewRequest
from schemas.system import EpisodeResetRequest

log = logging.getLogger(__name__)

#: returns why the episode cannot go on, or None
Abort = Callable[[], str | None]


def segments_span(segments) -> tuple[float, float]:
    """(start, end) [s sim] of a plan's or move's segments: the earliest start and the
    latest end."""
    return (min(seg.t_start for seg in segments),
            max(seg.t_start + seg.duration for seg in segments))


def wants_observation_move(plan) -> bool:
    """Whether a plan reply asks for another view: the planner failed because the object
    is outside the image at the start pose ((4.44e) infeasible at k = 0). Any other
    failure is the episode's end, not a reason to move."""
    return not plan.ok and plan.failure.problem == "4.44"


def observation_move_record(why: str, reply: ViewReply) -> dict:
    """One entry of the result file's ``observation_moves``: why, start [s sim] and
    duration [s] of the (4.46) move, and the view chosen (joints [deg], camera position
    and the point looked at [m], the view's parameters, what it expects to see)."""
    t_start, t_end = segments_span(reply.plan.segments)
    v = reply.view
    assert v is not None
    return {"reason": why, "source": v.source, "t_start": t_start,
            "duration": t_end - t_start, "q_goal_deg": np.rad2deg(v.q_goal).tolist(),
            "camera_position_m": list(v.pose_cam_in_base.position),
            "target_m": list(v.target_in_base), "distance_m": v.distance_m,
            "elevation_deg": v.elevation_deg, "azimuth_deg": v.azimuth_deg,
            "roll_deg": v.roll_deg, "markers_expected": list(v.markers_expected),
            "translation_std_mm": None if v.translation_std is None
            else 1e3 * v.translation_std,
            "covers": v.covers}


def plan_refusal(plan, t_now: float) -> str | None:
    """Why an offline plan reply cannot be executed at sim time ``t_now`` [s]: the
    planner failed, or the plan starts before now (it arrived too late); None if it
    can."""
    if not plan.ok:
        return f"planner failed at ({plan.failure.problem}): {plan.failure.reason}"
    t_plan = segments_span(plan.segments)[0]
    if t_now > t_plan:
        return (f"the plan arrived at sim time {t_now:.2f} s, after its start "
                f"{t_plan:.2f} s: raise --plan-lead")
    return None


def wait_until(predicate: Callable[[], bool], timeout: float, what: str,
               period: float = 0.05, abort: Abort | None = None) -> None:
    """Wait until predicate() holds; ``abort()`` returning a reason ends the wait early.

    Raises :class:`LaunchError` with that reason, or after ``timeout`` [s wall]."""
    deadline = time.monotonic() + timeout
    while not predicate():
        reason = abort() if abort is not None else None
        if reason:
            raise LaunchError(reason)
        if time.monotonic() > deadline:
            raise LaunchError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(period)


def wait_for_services(obs: Observer, timeout: float) -> None:
    """Wait [s wall] until every service of the stack has sent a heartbeat."""
    wait_until(lambda: set(SERVICES) <= set(obs.statuses), timeout,
               "heartbeats of " + ", ".join(SERVICES))


def reset_request(args: argparse.Namespace) -> EpisodeResetRequest:
    """The reset of ``--object`` or of the (6.3) seed. The seed goes with an explicit
    pose too: the sim draws the episode's realism values from it
    (``Realism.draw_episode``)."""
    pose = None if args.object is None else pose_from_matrix(args.object)
    return EpisodeResetRequest(start_state=args.q0, pose_obj_in_base=pose,
                               seed=int(args.seed))


def reset_episode(bus: Bus, obs: Observer, args: argparse.Namespace) -> None:
    """Reset the sim to the start state and the object pose of ``--object`` or of the
    (6.3) seed, wait until the streams show the new episode, forget the old one."""
    req = reset_request(args)
    t_before = obs.sim_time()
    if obs.ordered:  # the sim stands still (halted or before its first reset): forget
        # now, so that nothing of the new episode is lost (older ones are dropped)
        obs.clear_episode(None)
        with obs.lock:
            obs.min_episode = max([obs.min_episode] + [
                getattr(m, "episode", 0) + 1 for m in (
                    obs.state[1] if obs.state else None, obs.truth[1] if obs.truth else None)
                if m is not None])
            obs.state, obs.truth = None, None
    _, reply = bus.query(topics.RESET, req)
    if not reply.ok:
        raise LaunchError(f"episode reset refused: {reply.message}")
    if obs.ordered:
        with obs.lock:
            obs.episode = reply.episode
            obs.min_episode = reply.episode
        return
    # the new episode starts at sim time 0: wait until the streams show it
    wait_until(lambda: obs.sim_time() < t_before or t_before < 0.05, 10.0, "the reset")
    obs.clear_episode(reply.episode)


def plan_request(run_id: str, q: np.ndarray, est, stamp: float, t_start: float,
                 start_state: str, latest_start: float | None = None,
                 deadline_s: float | None = None) -> PlanRequest:
    """The offline plan request for the estimate ``est`` of sim time ``stamp`` [s], from
    the joints q [rad], starting at ``t_start`` [s sim]; a moving object's estimate
    (issue 17) sends its velocities and stamp, from which the planner predicts. A
    re-plan (``launcher.replan``) sends ``latest_start`` [s sim] and may bound the
    solve's wall time (``deadline_s``)."""
    moving = getattr(est, "linear_velocity", None) is not None
    return PlanRequest(
        request_id=run_id, q0=q, pose_obj_in_base=est.pose_obj_in_base, t_start=t_start,
        options=PlanOptions(start_state=start_state, latest_start_s=latest_start,
                            deadline_s=deadline_s),
        obj_linear_velocity=est.linear_velocity if moving else None,
        obj_angular_velocity=est.angular_velocity if moving else None,
        obj_turn_rate=getattr(est, "turn_rate", None) if moving else None,
        pose_stamp=float(stamp) if moving else None)


def request_plan(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                 result: dict):
    """The offline plan query for the newest estimate, from the measured joint state.

    Returns (plan, H_0^o of the estimate, requested start [s sim], (the estimate's
    stamp [s sim], the estimate))."""
    with obs.lock:
        t_est, valid, est = obs.estimate
        q_now = np.asarray(obs.state[1].q)
    if not valid or getattr(est, "rough", False):  # a rough pose never starts a grasp
        raise LaunchError("internal: a plan was about to be asked for an invalid or rough "
                          "estimate")
    t_req = time.monotonic()
    t_plan = obs.sim_time() + args.plan_lead
    _, plan = bus.query(topics.PLAN_REQUEST, plan_request(run_id, q_now, est, t_est, t_plan,
                                                          args.q0), timeout=args.plan_timeout)
    result["offline_plan_wall_s"] = time.monotonic() - t_req
    result["plan_estimate_stamp_s"] = t_est
    return plan, matrix_from_pose(est.pose_obj_in_base), t_plan, (t_est, est)


def replan_in_lead(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                   result: dict, lost: Abort, plan, H_est: np.ndarray, planned_on):
    """:mod:`launcher.replan` where the sim runs on: at the check time (leaving room for
    a solve as long as the first one), compare the newest estimate with the plan's
    (``planned_on``: its stamp and message) and re-plan once if the aim moved; the
    solve's wall time is bounded by the time left. Returns (plan, H_0^o)."""
    t_start = segments_span(plan.segments)[0]
    record = replan_block(check_time(t_start, False, result.get("offline_plan_wall_s")))
    result["replan"] = record
    if obs.sim_time() > record["check_time"]:
        record["skipped"] = "no time for a solve left in the plan lead"
        return plan, H_est
    wait_until(lambda: obs.sim_time() >= record["check_time"], args.execute_timeout,
               "the plan lead's re-plan check", abort=lost)
    with obs.lock:
        stamp, valid, est = obs.estimate
        q_now = np.asarray(obs.state[1].q)
    if not valid or getattr(est, "rough", False):
        record["skipped"] = "the estimate at the check is not valid"
        return plan, H_est
    check = replan_check(plan, planned_on[1], planned_on[0], est, stamp)
    record["checks"].append(check.record())
    budget = t_start - obs.sim_time() - REPLAN_MARGIN_S  # [s] ~ wall in realtime
    if not check.replan or budget <= 0.0:
        if check.replan:
            record["skipped"] = "no time for a solve left in the plan lead"
        obs.log_replan(check, record["skipped"] or "the plan kept")
        return plan, H_est
    t_req = time.monotonic()
    _, new = bus.query(topics.PLAN_REQUEST, plan_request(
        f"{run_id}-replan", q_now, est, stamp, t_start, args.q0, latest_start=t_start,
        deadline_s=budget), timeout=args.plan_timeout)
    result["replan_wall_s"] = time.monotonic() - t_req
    made = note_replan(record, new, check)
    obs.log_replan(check, "re-planned" if made else "the re-plan refused")
    if not made:
        return plan, H_est
    result["plan_estimate_stamp_s"] = stamp
    return checked_plan(new, matrix_from_pose(est.pose_obj_in_base), t_start, obs)


def move_to_view(bus: Bus, obs: Observer, args: argparse.Namespace, request_id: str,
                 why: str, pose: np.ndarray | None, rough: bool,
                 taken: list[np.ndarray], lost: Abort) -> dict:
    """Ask the planner for an observation view (issue 14) of the object at H_0^o ``pose``
    (``rough``: a rough pose), or without one the next view of the search over the (6.3)
    region that the views ``taken`` miss; wait until its (4.46) move has ended. Returns
    the result file's record of the move."""
    with obs.lock:
        q_now = np.asarray(obs.state[1].q)
    t_start = obs.sim_time() + args.plan_lead
    log.info("looking again (%s): %s", why, "search" if pose is None else
             ("rough pose" if rough else "estimate"))
    _, reply = bus.query(topics.VIEW_REQUEST, ViewRequest(
        request_id=request_id, q0=q_now, t_start=t_start,
        pose_obj_in_base=None if pose is None else pose_from_matrix(pose), rough=rough,
        q_taken=[q.tolist() for q in taken], reason=why), timeout=args.plan_timeout)
    if not reply.plan.ok:
        raise LaunchError(f"no observation view ({reply.plan.failure.problem}): "
                          f"{reply.plan.failure.reason} (looking again because: {why})")
    t_end = segments_span(reply.plan.segments)[1]  # the start is later if the solve was late
    wait_until(lambda: obs.sim_time() > t_end + args.settle, args.execute_timeout,
               "the end of the observation move", abort=lost)
    return observation_move_record(why, reply)


def observe_and_plan(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                     result: dict, lost: Abort):
    """Observe until the estimate is valid, then plan. Beyond the thesis, which assumes
    the object in view (issue 14): without a valid estimate within ``--look-after`` [s
    sim] of the start or of the last view, or when the planner finds the object outside
    the image at the start pose ((4.44e) infeasible at k = 0), move to a view the planner
    chooses (for the estimate, the rough pose, or by search) and observe and plan again,
    at most ``--max-views`` times. The moves go to ``result["observation_moves"]``.

    Returns (plan, H_0^o of the estimate it was planned for)."""
    moves: list[dict] = []
    result["observation_moves"] = moves
    looks = Looks(moving=track_motion(args))  # views taken (launcher.moving_view)
    with obs.lock:
        q_start, t_start = np.asarray(obs.state[1].q, dtype=float), obs.state[0]
    looks.start(q_start, t_start)
    t_look = 0.0  # [s sim] the current view's observation began

    readiness = PlanReadiness()  # a moving object: plan once its velocity settled

    def _looked(t0: float) -> bool:
        """A valid estimate since t0, or the look window after t0 is over."""
        return obs.valid_estimate_after(t0) or obs.sim_time() > t0 + args.look_after

    def _ready() -> bool:
        """The newest estimate is one to plan on (``launcher.plan_timing``), or invalid."""
        with obs.lock:
            stamp, valid, est = obs.estimate
        return not valid or readiness.ready(stamp, est)

    def _note_rough() -> bool:
        """Tracks a moving object's rough poses of this look (``Looks.note``)."""
        with obs.lock:
            est = obs.estimate[2] if obs.estimate is not None else None
        if est is not None:
            looks.note(est, t_look)
        return False

    while True:
        wait_until(lambda t0=t_look: _note_rough() or _looked(t0), args.observe_timeout,
                   "a valid object estimate or the end of the look window", abort=lost)
        if obs.valid_estimate_after(t_look):
            wait_until(_ready, args.observe_timeout, "a settled velocity estimate", abort=lost)
        if obs.valid_estimate_after(t_look):
            plan, H_est, t_plan, planned_on = request_plan(bus, obs, args, run_id, result)
            if not wants_observation_move(plan):
                plan, H_est = checked_plan(plan, H_est, t_plan, obs)
                if wants_replan_check(args, planned_on[1]):
                    plan, H_est = replan_in_lead(bus, obs, args, run_id, result, lost, plan,
                                                 H_est, planned_on)
                return plan, H_est
            why, pose, rough, image = f"planner: {plan.failure.reason}", H_est, False, None
        else:
            found = obs.rough_after(t_look)  # the pose and its image's stamp, together
            pose, image = (None, None) if found is None else found
            rough = pose is not None
            why = (f"no valid estimate within {args.look_after:g} s"
                   + (", a rough pose" if rough else ", no markers"))
        check_may_look_again(args, len(moves), why)
        pose, taken = looks.request(pose, rough, image, obs.sim_time(), args)
        moves.append(move_to_view(bus, obs, args, f"{run_id}-view{len(moves) + 1}", why,
                                  pose, rough, taken, lost))
        t_look = obs.sim_time()
        looks.moved(np.deg2rad(moves[-1]["q_goal_deg"]), t_look)
        readiness.restart()


def check_may_look_again(args: argparse.Namespace, n_moves: int, why: str) -> None:
    """:class:`LaunchError` when no further observation move is allowed: moves are off
    (``--no-observation-move``) or ``--max-views`` were made already."""
    if args.no_observation_move:
        raise LaunchError(f"object not usable from the start pose ({why}) and "
                          "--no-observation-move is set")
    if n_moves >= args.max_views:
        raise LaunchError(f"object not found after {n_moves} observation views "
                          f"(last: {why})")


def checked_plan(plan, H_est: np.ndarray, t_requested: float, obs: Observer):
    """(plan, H_est) if the plan succeeded and starts [s sim] after now, else
    :class:`LaunchError`."""
    t_now = obs.sim_time()
    if plan.ok:
        # the planner starts a late plan later than requested (the arm waits at rest)
        t_plan = segments_span(plan.segments)[0]
        if t_plan > t_requested + 1e-9:
            log.info("the plan starts at %.2f s instead of %.2f s (solving took longer "
                     "than --plan-lead)", t_plan, t_requested)
    reason = plan_refusal(plan, t_now)
    if reason:
        raise LaunchError(reason)
    return plan, H_est


def execute(obs: Observer, plan, args: argparse.Namespace, offline_plan_wall_s: float,
            lost: Abort) -> None:
    """Wait until ``--settle`` [s sim] after the plan's end (the planner published the
    plan to the controller itself, planner/plan), then a moment for the last truth."""
    t_end = segments_span(plan.segments)[1]
    log.info("plan received (%.2f s wall), executing until t = %.2f s",
             offline_plan_wall_s, t_end)
    wait_until(lambda: obs.sim_time() > t_end + args.settle, args.execute_timeout,
               "the end of the plan", abort=lost)
    time.sleep(0.3)
    if lost():
        raise LaunchError(lost())
