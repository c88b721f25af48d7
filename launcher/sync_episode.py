"""The episode's decisions in the deterministic lockstep (issue 19, :mod:`common.sync`).

The launcher is a stage like the others: it decides on the estimates in order, each
at its own stamp s [s sim], and reports after each one that it has decided up to s
(``launch/progress``), so the planner (and through it the controller and the sim)
does not pass s before the launcher's decision on s is out. A plan request decided on
the estimate s asks for the arm's joints at s and a start at s + ``--plan-lead``; the
query carries s as its stamp, and the progress to s goes out only after the reply, so
the sim waits while the plan is solved. A tracked moving object's plan is followed by
the re-plan check (``launcher.replan``): the launcher decides the estimates up to its
check time, the check on the first one from then on, and a re-plan is asked stamped
with that one's stamp, like the plan. After that the launcher decides nothing more
in the episode (progress ``final``) and tells the sim to halt at the plan's end +
``--settle`` + :data:`HALT_MARGIN_S` (``launch/halt``), so that the figures of every
service stop at the same sim time in every run; after an observation move it decides again on the
estimates after the move's end + ``--settle``.

The rules are those of :func:`launcher.episode.observe_and_plan`, taken per estimate
instead of on the newest one at a wall-clock poll: plan on the first valid estimate of
the current view, or after ``--look-after`` without one move to another view (for the
rough pose when the estimate is a rough one from an image of this view, else the
search's next view).
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from common.bus import Bus
from common.convert import matrix_from_pose, pose_from_matrix
from common.sync import HANDLE_LOOKAHEAD, SYNC_TIMEOUT
from launcher.episode import (
    Abort,
    check_may_look_again,
    checked_plan,
    observation_move_record,
    plan_request,
    segments_span,
    wait_until,
    wants_observation_move,
)
from launcher.errors import LaunchError
from launcher.moving_view import Looks
from launcher.observer import Observer
from launcher.plan_timing import PlanReadiness
from launcher.processes import track_motion
from launcher.replan import (
    check_time,
    note_replan,
    replan_block,
    replan_check,
    wants_replan_check,
)
from schemas import topics
from schemas.planning import ViewRequest
from schemas.system import SimHalt, SyncProgress

__all__ = ["HALT_MARGIN_S", "QUIET_S", "LaunchProgress", "halt_after", "observe_and_plan_in_order",
           "wait_until_quiet"]

#: [s sim] the sim halts this long after the plan's end + ``--settle``
HALT_MARGIN_S = 0.05
#: [s wall] after the halt every service's heartbeat must be this much newer (its queues
#: drained, its figures final)
QUIET_S = 2.0

log = logging.getLogger(__name__)


class LaunchProgress:
    """Publishes the launcher's progress of one episode (``launch/progress``)."""

    def __init__(self, bus: Bus, episode: int) -> None:
        self._pub = bus.publisher(topics.LAUNCH_PROGRESS)
        self.episode = episode
        self.stamp = -np.inf  # [s sim] the newest reported

    def decided(self, stamp: float, final: bool = False) -> None:
        """Every decision on the estimates up to ``stamp`` [s sim] is out."""
        self.stamp = max(self.stamp, stamp)
        self._pub.put(SyncProgress(service="launch", episode=self.episode,
                                   stamp=float(self.stamp), final=final), stamp=self.stamp)


def _joints_at(obs: Observer, stamp: float) -> np.ndarray:
    """[rad] the arm's measured joints at ``stamp`` [s sim]."""
    state = obs.state_at(stamp)
    if state is None:
        raise LaunchError(f"internal: no joint state at or before {stamp:.3f} s")
    return np.asarray(state.q, dtype=float)


def observe_and_plan_in_order(bus: Bus, obs: Observer, args: argparse.Namespace,
                              run_id: str, result: dict, lost: Abort,
                              progress: LaunchProgress):
    """:func:`launcher.episode.observe_and_plan` with every decision tied to an
    estimate's stamp (module docstring). Returns (plan, H_0^o of the estimate)."""
    if args.plan_lead < 2 * HANDLE_LOOKAHEAD:
        raise LaunchError(f"--plan-lead {args.plan_lead:g} s is too short for the "
                          f"deterministic lockstep (>= {2 * HANDLE_LOOKAHEAD:g} s)")
    moves: list[dict] = []
    result["observation_moves"] = moves
    looks = Looks(moving=track_motion(args))  # views taken (launcher.moving_view)
    t_look = 0.0  # [s sim] the current view's observation began
    readiness = PlanReadiness()  # a moving object: plan once its velocity settled
    # a stage's gate may wait SYNC_TIMEOUT before it goes on (and counts a loss): the
    # launcher waits longer, so that a slow stage is a counted loss, not an abort
    timeout = max(args.observe_timeout, SYNC_TIMEOUT + 30.0)
    while True:
        item = obs.next_estimate(timeout)
        reason = lost()
        if reason:
            raise LaunchError(reason)
        if item is None:
            raise LaunchError(f"timed out after {timeout:.0f} s waiting for "
                              "the next object estimate")
        s, valid, est = item
        if est.episode != progress.episode:
            continue  # from before the reset
        if s <= t_look:  # on the way to the current view: nothing to decide
            progress.decided(s)
            continue
        if not looks.taken:
            looks.start(_joints_at(obs, s), s)
        rough = bool(getattr(est, "rough", False))
        image = getattr(est, "measurement_stamp", None)
        looks.note(est, t_look)
        if valid and not rough and not readiness.ready(s, est):
            progress.decided(s)  # a moving object's velocity has not settled yet
            continue
        if valid and not rough:
            plan, H_est, t_plan = _request_plan(bus, obs, args, run_id, result, s, est)
            if not wants_observation_move(plan):
                plan, H_est = checked_plan(plan, H_est, t_plan, obs)
                if wants_replan_check(args, est):
                    progress.decided(s)
                    plan, H_est, s = _replan_in_lead(bus, obs, args, run_id, result, lost,
                                                     progress, plan, H_est, s, est)
                progress.decided(s, final=True)
                return plan, H_est
            why, pose, is_rough = f"planner: {plan.failure.reason}", H_est, False
        elif s > t_look + args.look_after:
            is_rough = rough and image is not None and image > t_look
            pose = matrix_from_pose(est.pose_obj_in_base) if is_rough else None
            why = (f"no valid estimate within {args.look_after:g} s"
                   + (", a rough pose" if is_rough else ", no markers"))
        else:
            progress.decided(s)
            continue
        check_may_look_again(args, len(moves), why)
        pose, taken = looks.request(pose, is_rough, image if is_rough else None, s, args)
        record = _move_to_view(bus, obs, args, f"{run_id}-view{len(moves) + 1}", why, s,
                               pose, is_rough, taken)
        moves.append(record)
        t_look = record["t_start"] + record["duration"] + args.settle
        looks.moved(np.deg2rad(record["q_goal_deg"]), t_look)
        readiness.restart()
        progress.decided(t_look)  # nothing is decided before the view is reached


def _request_plan(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                  result: dict, stamp: float, est, t_plan: float | None = None,
                  latest_start: float | None = None):
    """The offline plan query decided on the estimate at ``stamp`` [s sim]: from the
    joints at ``stamp``, starting at ``t_plan`` (default ``stamp`` + ``--plan-lead``);
    a re-plan passes ``latest_start`` and keeps the first solve's wall time."""
    t_req = time.monotonic()
    t_plan = stamp + args.plan_lead if t_plan is None else t_plan
    request = plan_request(run_id, _joints_at(obs, stamp), est, stamp, t_plan, args.q0,
                           latest_start=latest_start)
    _, plan = bus.query(topics.PLAN_REQUEST, request, stamp=stamp, timeout=args.plan_timeout)
    key = "offline_plan_wall_s" if latest_start is None else "replan_wall_s"
    result[key] = time.monotonic() - t_req
    if latest_start is None or plan.ok:
        result["plan_estimate_stamp_s"] = stamp
    return plan, matrix_from_pose(est.pose_obj_in_base), t_plan


def _replan_in_lead(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                    result: dict, lost: Abort, progress: LaunchProgress, plan, H_est,
                    s_plan: float, est_plan):
    """:mod:`launcher.replan` in the deterministic lockstep: decide on the estimates after
    ``s_plan`` until the check time, compare the first one from then on, re-plan once if
    the aim moved. Returns (plan, H_0^o of its estimate, the last stamp decided)."""
    t_start = segments_span(plan.segments)[0]
    record = replan_block(check_time(t_start, True, None))
    result["replan"] = record
    timeout = max(args.observe_timeout, SYNC_TIMEOUT + 30.0)
    s = s_plan
    while True:
        item = obs.next_estimate(timeout)
        if lost():
            raise LaunchError(lost())
        if item is None:
            raise LaunchError(f"timed out after {timeout:.0f} s waiting for the next "
                              "object estimate (the plan lead's re-plan check)")
        s, valid, est = item
        if est.episode != progress.episode:
            continue
        if s < record["check_time"]:
            progress.decided(s)
            continue
        if s + 2 * HANDLE_LOOKAHEAD > t_start:
            record["skipped"] = "no estimate in time"
        elif not valid or getattr(est, "rough", False):
            record["skipped"] = "the estimate at the check is not valid"
        else:
            check = replan_check(plan, est_plan, s_plan, est, s)
            record["checks"].append(check.record())
            if not check.replan:
                obs.log_replan(check, "the plan kept")
            else:
                new, H_new, _ = _request_plan(bus, obs, args, f"{run_id}-replan", result, s,
                                              est, t_plan=t_start, latest_start=t_start)
                made = note_replan(record, new, check)
                obs.log_replan(check, "re-planned" if made else "the re-plan refused")
                if made:
                    return checked_plan(new, H_new, t_start, obs) + (s,)
        return plan, H_est, s


def _move_to_view(bus: Bus, obs: Observer, args: argparse.Namespace, request_id: str,
                  why: str, stamp: float, pose: np.ndarray | None, rough: bool,
                  taken: list[np.ndarray]) -> dict:
    """The observation view and its (4.46) move, decided on the estimate at ``stamp``;
    returns the result file's record of the move (the launcher does not wait for its
    end: it decides on the estimates after it)."""
    log.info("looking again (%s): %s", why, "search" if pose is None else
             ("rough pose" if rough else "estimate"))
    _, reply = bus.query(topics.VIEW_REQUEST, ViewRequest(
        request_id=request_id, q0=_joints_at(obs, stamp), t_start=stamp + args.plan_lead,
        pose_obj_in_base=None if pose is None else pose_from_matrix(pose), rough=rough,
        q_taken=[q.tolist() for q in taken], reason=why), stamp=stamp,
        timeout=args.plan_timeout)
    if not reply.plan.ok:
        raise LaunchError(f"no observation view ({reply.plan.failure.problem}): "
                          f"{reply.plan.failure.reason} (looking again because: {why})")
    return observation_move_record(why, reply)


def halt_after(bus: Bus, plan, args: argparse.Namespace, episode: int) -> float:
    """Tell the sim to stop at the plan's end + ``--settle`` + :data:`HALT_MARGIN_S`;
    returns that sim time [s]."""
    t_halt = segments_span(plan.segments)[1] + args.settle + HALT_MARGIN_S
    bus.publisher(topics.LAUNCH_HALT).put(SimHalt(episode=episode, t_halt=t_halt),
                                           stamp=t_halt)
    return t_halt


def wait_until_quiet(obs: Observer, services: tuple[str, ...], t_halt: float,
                     timeout: float, lost: Abort) -> None:
    """Wait until the sim stands at ``t_halt`` [s sim] and every service has sent a
    heartbeat :data:`QUIET_S` after that was seen (its figures are then final)."""
    wait_until(lambda: obs.sim_time() >= t_halt - 0.0015, timeout, "the sim's halt",
               abort=lost)
    t_seen = time.monotonic()
    wait_until(lambda: all(obs.status_wall.get(s, 0.0) > t_seen + QUIET_S
                           for s in services), timeout, "the heartbeats after the halt",
               abort=lost)
