"""The episode: reset, observe until the estimate is valid, plan (after an observation
move when needed), and execute until the plan's end."""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable

import numpy as np

from common.bus import Bus
from common.convert import matrix_from_pose, pose_from_matrix
from launcher.errors import LaunchError
from launcher.observer import Observer
from launcher.processes import SERVICES
from models.params import SCENARIO
from schemas import topics
from schemas.planning import MoveRequest, PlanOptions, PlanRequest
from schemas.system import EpisodeResetRequest

log = logging.getLogger(__name__)

OBSERVATION_POSE = np.asarray(SCENARIO.q0_a)  # [rad] (6.1a): the (6.3) region in view

#: returns why the episode cannot go on, or None
Abort = Callable[[], str | None]


def segments_span(segments) -> tuple[float, float]:
    """(start, end) [s sim] of a plan's or move's segments: the earliest start and the
    latest end."""
    return (min(seg.t_start for seg in segments),
            max(seg.t_start + seg.duration for seg in segments))


def at_pose(q: np.ndarray, q_goal: np.ndarray, tol: float = 0.01) -> bool:
    """Whether every joint of ``q`` is within ``tol`` [rad] of ``q_goal``."""
    return bool(np.all(np.abs(np.asarray(q) - np.asarray(q_goal)) < tol))


def wants_observation_move(plan) -> bool:
    """Whether a plan reply asks for the observation pose: the planner failed because
    the object is outside the image at the start pose ((4.44e) infeasible at k = 0).
    Any other failure is the episode's end, not a reason to move."""
    return not plan.ok and plan.failure.problem == "4.44"


def observation_move_record(why: str, segments) -> dict:
    """The result file's ``observation_move``: why, start [s sim] and duration [s] of
    the (4.46) move's ``segments`` and its goal (6.1a) [deg]."""
    t_start, t_end = segments_span(segments)
    return {"reason": why, "t_start": t_start, "duration": t_end - t_start,
            "q_goal_deg": np.rad2deg(OBSERVATION_POSE).tolist()}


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
    _, reply = bus.query(topics.RESET, req)
    if not reply.ok:
        raise LaunchError(f"episode reset refused: {reply.message}")
    # the new episode starts at sim time 0: wait until the streams show it
    wait_until(lambda: obs.sim_time() < t_before or t_before < 0.05, 10.0, "the reset")
    obs.clear_episode(reply.episode)


def request_plan(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                 result: dict):
    """The offline plan query for the newest estimate, from the measured joint state.

    Returns (plan, H_0^o of the estimate, requested start [s sim])."""
    with obs.lock:
        _, _, est = obs.estimate
        q_now = np.asarray(obs.state[1].q)
    t_req = time.monotonic()
    t_plan = obs.sim_time() + args.plan_lead
    _, plan = bus.query(topics.PLAN_REQUEST, PlanRequest(
        request_id=run_id, q0=q_now, pose_obj_in_base=est.pose_obj_in_base,
        t_start=t_plan, options=PlanOptions(start_state=args.q0)), timeout=args.plan_timeout)
    result["offline_plan_wall_s"] = time.monotonic() - t_req
    return plan, matrix_from_pose(est.pose_obj_in_base), t_plan


def move_to_observe(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                    why: str, lost: Abort) -> dict:
    """Move the arm at rest to the observation pose (6.1a) with a (4.46) move and wait
    until it has arrived: used when the object is not (well enough) in view from the
    start state. Returns what was done, for the result file."""
    with obs.lock:
        q_now = np.asarray(obs.state[1].q)
    t_start = obs.sim_time() + args.plan_lead
    log.info("object not usable from the start pose (%s): moving to the observation pose",
             why)
    _, move = bus.query(topics.MOVE_REQUEST, MoveRequest(
        request_id=f"{run_id}-observe", q0=q_now, q_goal=OBSERVATION_POSE, t_start=t_start),
        timeout=args.plan_timeout)
    if not move.ok:
        raise LaunchError(f"the observation move failed ({move.failure.problem}): "
                          f"{move.failure.reason}")
    t_end = segments_span(move.segments)[1]  # the start is later if the solve was late
    wait_until(lambda: obs.sim_time() > t_end + args.settle, args.execute_timeout,
               "the end of the observation move", abort=lost)
    return observation_move_record(why, move.segments)


def observe_and_plan(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                     result: dict, lost: Abort):
    """Observe until the estimate is valid, then plan. When there is no valid estimate
    within ``--look-after`` [s sim] or the planner finds the object outside the image at
    the start pose ((4.44e) infeasible at k = 0), move to the observation pose first
    (beyond the thesis, which assumes the object in view) and observe and plan again.

    Returns (plan, H_0^o of the estimate it was planned for)."""
    def _estimate_by(t_sim: float) -> bool:
        return obs.valid_estimate_after(0.0) or obs.sim_time() > t_sim

    wait_until(lambda: _estimate_by(args.look_after), args.observe_timeout,
               "a valid object estimate or the end of the look window", abort=lost)
    why = None
    with obs.lock:
        at_observation_pose = at_pose(obs.state[1].q, OBSERVATION_POSE)
    if not obs.valid_estimate_after(0.0) and at_observation_pose:
        wait_until(lambda: obs.valid_estimate_after(0.0), args.observe_timeout,
                   "a valid object estimate", abort=lost)
    if not obs.valid_estimate_after(0.0):
        why = f"no valid estimate within {args.look_after:g} s"
    else:
        plan, H_est, t_plan = request_plan(bus, obs, args, run_id, result)
        if not wants_observation_move(plan):
            return checked_plan(plan, H_est, t_plan, obs)
        why = f"planner: {plan.failure.reason}"
    if args.no_observation_move:
        raise LaunchError(f"object not usable from the start pose ({why}) and "
                          "--no-observation-move is set")
    result["observation_move"] = move_to_observe(bus, obs, args, run_id, why, lost)
    t_arrived = obs.sim_time()
    wait_until(lambda: obs.valid_estimate_after(t_arrived), args.observe_timeout,
               "a valid object estimate at the observation pose", abort=lost)
    return checked_plan(*request_plan(bus, obs, args, run_id, result), obs)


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
