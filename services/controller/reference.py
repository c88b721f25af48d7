"""The controller's reference: the plan's splines on the whole timeline (4.63a/b), with
online updates applied from their valid-from time and never a jump.

A B-spline segment of the plan (``schemas.planning.BSplineSegment``) becomes a
``models.trajectory.Segment`` with its exact cubic pieces computed on arrival, so that
one 1 kHz tick costs a bisection and a Horner step (docs/online_update.md).

Updates (Sec. 4.5): a ``TrajectoryUpdate`` names the plan revision it modifies and the
sim time from which it is valid. It is rejected and counted by reason (counter
``rejected_<reason>``, checked in this order):

- ``duplicate``: its revision was received before (since the current plan);
- ``out_of_order``: its revision is not newer than the accepted one (it arrived after
  a newer one was accepted), or its base revision is newer than the accepted one and
  was never received (it arrived before the update it builds on);
- ``stale``: its base revision is otherwise not the latest accepted one (it builds on
  an older or a rejected revision; or there is no plan);
- ``past``: it is valid from a time already passed;
- ``non_finite``: a time, knot or control point is NaN or infinite;
- ``malformed``: the segments cannot be converted, or they overlap on the timeline;
- ``jump``: the new reference would jump at its valid-from time (position, velocity
  or acceleration differ from the current reference beyond a tolerance).

An update on the accepted revision is accepted even when a newer one was received
before (a swapped pair: the newer one, built on the late one, was rejected): updates
form a chain by their base revisions, so applying it is consistent. An accepted
update takes effect only at ``valid_from``. ``accepted_revision`` (the
newest accepted, pending or applied) and ``seen_revision`` (the newest received) are
what the planner bases its next update on (``services.planner.online_node``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.trajectory import Segment, Timeline
from schemas.planning import Plan, TrajectoryUpdate

__all__ = ["PlanReferenceError", "Reference", "UpdateRejectedError", "plan_state_at",
           "resume_mismatch"]

ROBOT_SEGMENTS = ("approach", "grasp", "retreat")
REJECT_REASONS = ("duplicate", "out_of_order", "stale", "past", "non_finite", "malformed",
                  "jump")



class PlanReferenceError(ValueError):
    """Base error of the reference (a plan or update that cannot be used)."""


class UpdateRejectedError(PlanReferenceError):
    """An online update that is stale, out of order, in the past, or would jump."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def _robot_timeline(segments: dict[str, Segment]) -> Timeline | None:
    """The robot segments (4.63a) in time order, None without any."""
    robot = [segments[n] for n in ROBOT_SEGMENTS if n in segments]
    return Timeline(sorted(robot, key=lambda s: s.t_start)) if robot else None


def plan_state_at(plan: Plan, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(q, qd) of the plan's robot reference (4.63a) at sim time t [s]."""
    robot = _robot_timeline({s.name: Segment.from_message(s) for s in plan.segments
                             if s.name in ROBOT_SEGMENTS})
    if robot is None:
        raise PlanReferenceError(f"plan {plan.revision} has no robot segment")
    q, qd, _ = robot.evaluate(t)
    return q, qd


def resume_mismatch(plan: Plan, t: float, q: np.ndarray, qd: np.ndarray,
                    tolerance: tuple[float, float]) -> str | None:
    """Why a plan that started before t cannot be joined from the measured (q, qd)
    without a jump (None when it can): the reference at t must be within
    ``tolerance`` = (position [rad], velocity [rad/s]) of the measured state."""
    q_ref, qd_ref = plan_state_at(plan, t)
    dq, dqd = float(np.max(np.abs(q_ref - q))), float(np.max(np.abs(qd_ref - qd)))
    if dq > tolerance[0] or dqd > tolerance[1]:
        return (f"reference at t = {t:.3f} s is {dq:.4f} rad / {dqd:.3f} rad/s from the "
                f"measured state (tolerance {tolerance[0]} rad / {tolerance[1]} rad/s)")
    return None


def _finite_update(update: TrajectoryUpdate) -> bool:
    """Every number of the update is finite (a constructed, not decoded, message may
    carry NaN: the wire decoder already refuses it)."""
    if not np.isfinite(update.valid_from):
        return False
    for seg in update.segments:
        if not (np.isfinite(seg.t_start) and np.isfinite(seg.duration)):
            return False
        if not (np.all(np.isfinite(np.asarray(seg.knots, dtype=float)))
                and np.all(np.isfinite(np.asarray(seg.control_points, dtype=float)))):
            return False
    return True


@dataclass
class Reference:
    """The current plan plus pending updates; ``robot_reference`` at 1 kHz.

    ``pending`` holds (valid_from [s], revision, robot timeline, finger timeline) of
    each accepted update, the timelines built on arrival (the current reference with
    every earlier pending update and this one applied).
    """

    jump_tolerance: tuple[float, float, float] = (1e-4, 1e-3, 0.05)  # [rad, rad/s, rad/s^2]
    revision: int | None = None
    robot: Timeline | None = None
    fingers: Timeline | None = None
    pending: list[tuple[float, int, Timeline, Timeline | None]] = field(default_factory=list)
    seen: set[int] = field(default_factory=set)  # revisions received since the plan
    seen_revision: int | None = None  # the newest revision received (plan or update)
    counters: dict[str, int] = field(default_factory=lambda: {
        "plans": 0, "plans_malformed": 0, "updates_accepted": 0, "updates_applied": 0,
        **{f"rejected_{reason}": 0 for reason in REJECT_REASONS}})

    def set_plan(self, plan: Plan) -> None:
        """Replace everything by a new offline plan."""
        try:
            segs = {s.name: Segment.from_message(s) for s in plan.segments}
            robot = _robot_timeline(segs)
            fingers = Timeline([segs["fingers"]]) if "fingers" in segs else None
        except (PlanReferenceError, ValueError) as exc:
            self.counters["plans_malformed"] += 1
            raise PlanReferenceError(f"plan {plan.revision}: {exc}") from exc
        if robot is None:
            self.counters["plans_malformed"] += 1
            raise PlanReferenceError(f"plan {plan.revision} has no robot segment")
        self.robot, self.fingers = robot, fingers
        self.revision = plan.revision
        self.pending.clear()
        # a restarted planner counts revisions from 1 again: forget the old ones
        self.seen = {plan.revision}
        self.seen_revision = plan.revision
        self.counters["plans"] += 1

    def _latest_revision(self) -> int | None:
        return self.pending[-1][1] if self.pending else self.revision

    def _latest_timelines(self) -> tuple[Timeline, Timeline | None]:
        """The robot and finger timelines with every pending update applied."""
        if self.pending:
            _, _, robot, fingers = self.pending[-1]
            return robot, fingers
        return self.robot, self.fingers

    @property
    def accepted_revision(self) -> int | None:
        """The newest accepted revision (pending or applied), None without a plan."""
        return self._latest_revision()

    def add_update(self, update: TrajectoryUpdate, now: float) -> None:
        """Validate and schedule an update; raises ``UpdateRejectedError`` (counted)."""
        def reject(reason: str, detail: str) -> None:
            self.counters[f"rejected_{reason}"] += 1
            raise UpdateRejectedError(reason, detail)

        latest = self._latest_revision()
        if latest is None:
            reject("stale", "no plan yet")
        rev = update.revision
        if rev in self.seen:
            reject("duplicate", f"revision {rev} received before")
        self.seen.add(rev)
        base = update.base_revision
        self.seen_revision = rev if self.seen_revision is None else max(self.seen_revision, rev)
        if rev <= latest:
            reject("out_of_order", f"revision {rev} not newer than the accepted {latest}")
        if base != latest:
            if base > latest and base not in self.seen:
                reject("out_of_order", f"base revision {base} not received yet "
                                       f"(accepted {latest})")
            reject("stale", f"base revision {base}, current {latest}")
        if update.valid_from < now:
            reject("past", f"valid from {update.valid_from:.4f} s < now {now:.4f} s")
        if not _finite_update(update):
            reject("non_finite", "a time, knot or control point is not finite")
        robot, fingers = self._latest_timelines()
        try:
            new = {s.name: Segment.from_message(s) for s in update.segments}
            robot_new = robot.replaced(new, ROBOT_SEGMENTS)
            fingers_new = None if fingers is None else fingers.replaced(new, ("fingers",))
        except (PlanReferenceError, ValueError) as exc:
            reject("malformed", str(exc))
        # The reference must not jump where the update takes over.
        before = robot.evaluate(update.valid_from)
        after = robot_new.evaluate(update.valid_from)
        for kind, (b, a, tol) in enumerate(zip(before, after, self.jump_tolerance, strict=True)):
            if np.abs(a - b).max() > tol:
                reject("jump", f"{('position', 'velocity', 'acceleration')[kind]} differs by "
                               f"{np.abs(a - b).max():.3g} at {update.valid_from:.4f} s")
        self.pending.append((update.valid_from, update.revision, robot_new, fingers_new))
        self.counters["updates_accepted"] += 1

    def advance(self, now: float) -> None:
        """Apply every pending update whose valid-from time has come."""
        while self.pending and self.pending[0][0] <= now:
            _, self.revision, self.robot, self.fingers = self.pending.pop(0)
            self.counters["updates_applied"] += 1

    def robot_reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(q_d, qd_d, qdd_d) at t [s], or None without a plan."""
        return None if self.robot is None else self.robot.evaluate(t)

    def finger_reference(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(q_h,d, qd_h,d) at t [s], or None without a finger plan (4.63b)."""
        if self.fingers is None:
            return None
        pos, vel, _ = self.fingers.evaluate(t)
        return pos, vel

    @property
    def t_end(self) -> float | None:
        """End [s] of the robot timeline."""
        return None if self.robot is None else self.robot.t_end
