"""The controller's reference: the plan's splines on the whole timeline (4.63a/b), with
online updates applied from their valid-from time and never a jump.

A B-spline segment of the plan (``schemas.planning.BSplineSegment``) is converted once
into exact piecewise cubic polynomials in absolute time, so that one 1 kHz tick costs a
bisection and a Horner step (the general Cox-de Boor evaluation of ``models.bspline``
takes ~250 us for position, velocity and acceleration; too slow for a 1 kHz loop).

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
- ``malformed``: the segments cannot be converted;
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

import bisect
from dataclasses import dataclass, field

import numpy as np

from models.bspline import CubicBSpline
from schemas.planning import BSplineSegment, Plan, TrajectoryUpdate

ROBOT_SEGMENTS = ("approach", "grasp", "retreat")
REJECT_REASONS = ("duplicate", "out_of_order", "stale", "past", "non_finite", "malformed",
                  "jump")
N_CHANNELS = 7  # joints of the arm and of the hand


class PlanReferenceError(ValueError):
    """Base error of the reference (a plan or update that cannot be used)."""


class UpdateRejectedError(PlanReferenceError):
    """An online update that is stale, out of order, in the past, or would jump."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class PolySegment:
    """One plan segment as exact cubic pieces in absolute time t [s].

    ``breaks`` (n+1,) are the piece boundaries; ``coeffs`` (n, 4, dim) hold
    c0 + c1 dt + c2 dt^2 + c3 dt^3 with dt = t - breaks[i].
    """

    name: str
    breaks: np.ndarray
    coeffs: np.ndarray

    @property
    def t_start(self) -> float:
        return float(self.breaks[0])

    @property
    def t_end(self) -> float:
        return float(self.breaks[-1])

    @classmethod
    def from_message(cls, seg: BSplineSegment) -> PolySegment:
        """Exact conversion: each knot span of a cubic spline is one cubic polynomial."""
        if seg.degree != 3:
            raise PlanReferenceError(f"segment {seg.name!r}: only cubic splines, got {seg.degree}")
        spline = CubicBSpline.from_knots_and_control_points(
            np.asarray(seg.knots, dtype=float), np.asarray(seg.control_points, dtype=float), 3)
        a, b = spline.domain
        knots = np.unique(np.asarray(seg.knots, dtype=float))
        knots = knots[(knots >= a) & (knots <= b)]
        scale = seg.duration / (b - a)  # dt/ds
        breaks = seg.t_start + (knots - a) * scale
        coeffs = []
        for s0, s1 in zip(knots[:-1], knots[1:], strict=True):
            # four samples of the span determine its cubic exactly
            s = np.linspace(s0, s1, 4)
            values = spline.evaluate(s).reshape(4, -1)
            dt = (s - s0) * scale
            V = np.vander(dt, 4, increasing=True)
            coeffs.append(np.linalg.solve(V, values))
        c = np.asarray(coeffs)
        if not np.all(np.isfinite(c)):
            raise PlanReferenceError(f"segment {seg.name!r} is not finite")
        return cls(name=seg.name, breaks=breaks, coeffs=c)

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) at t, clamped to the segment.

        A segment of 3 n channels holds the thesis' nodes Q_k = [q_k, qd_k, u_k]
        (4.47): position, velocity and acceleration are its three interpolated
        channel groups. A segment of n channels holds positions only; velocity and
        acceleration are its time derivatives.
        """
        t = min(max(t, self.t_start), self.t_end)
        i = min(max(bisect.bisect_right(self.breaks, t) - 1, 0), len(self.coeffs) - 1)
        c = self.coeffs[i]
        dt = t - self.breaks[i]
        pos = c[0] + dt * (c[1] + dt * (c[2] + dt * c[3]))
        if c.shape[1] == 3 * N_CHANNELS:
            n = N_CHANNELS
            return pos[:n], pos[n:2 * n], pos[2 * n:]
        vel = c[1] + dt * (2.0 * c[2] + dt * 3.0 * c[3])
        acc = 2.0 * c[2] + 6.0 * dt * c[3]
        return pos, vel, acc


def plan_state_at(plan: Plan, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(q, qd) of the plan's robot reference (4.63a) at sim time t [s]."""
    robot = sorted((PolySegment.from_message(s) for s in plan.segments
                    if s.name in ROBOT_SEGMENTS), key=lambda s: s.t_start)
    if not robot:
        raise PlanReferenceError(f"plan {plan.revision} has no robot segment")
    q, qd, _ = Timeline(robot).evaluate(t)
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


@dataclass
class Timeline:
    """Consecutive segments; holds the first value before and the last after (4.63)."""

    segments: list[PolySegment]

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        segs = self.segments
        if t < segs[0].t_start:
            pos, _, _ = segs[0].evaluate(segs[0].t_start)
            return pos, np.zeros_like(pos), np.zeros_like(pos)
        for seg in segs:
            if t <= seg.t_end:
                return seg.evaluate(t)
        pos, _, _ = segs[-1].evaluate(segs[-1].t_end)
        return pos, np.zeros_like(pos), np.zeros_like(pos)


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
    """The current plan plus pending updates; ``evaluate`` at 1 kHz."""

    jump_tolerance: tuple[float, float, float] = (1e-4, 1e-3, 0.05)  # [rad, rad/s, rad/s^2]
    revision: int | None = None
    robot: Timeline | None = None
    fingers: Timeline | None = None
    pending: list[tuple[float, int, dict[str, PolySegment]]] = field(default_factory=list)
    seen: set[int] = field(default_factory=set)  # revisions received since the plan
    seen_revision: int | None = None  # the newest revision received (plan or update)
    counters: dict[str, int] = field(default_factory=lambda: {
        "plans": 0, "plans_malformed": 0, "updates_accepted": 0, "updates_applied": 0,
        **{f"rejected_{reason}": 0 for reason in REJECT_REASONS}})

    def set_plan(self, plan: Plan) -> None:
        """Replace everything by a new offline plan."""
        try:
            segs = {s.name: PolySegment.from_message(s) for s in plan.segments}
        except (PlanReferenceError, ValueError) as exc:
            self.counters["plans_malformed"] += 1
            raise PlanReferenceError(f"plan {plan.revision}: {exc}") from exc
        robot = [segs[n] for n in ROBOT_SEGMENTS if n in segs]
        if not robot:
            self.counters["plans_malformed"] += 1
            raise PlanReferenceError(f"plan {plan.revision} has no robot segment")
        self.robot = Timeline(sorted(robot, key=lambda s: s.t_start))
        self.fingers = Timeline([segs["fingers"]]) if "fingers" in segs else None
        self.revision = plan.revision
        self.pending.clear()
        # a restarted planner counts revisions from 1 again: forget the old ones
        self.seen = {plan.revision}
        self.seen_revision = plan.revision
        self.counters["plans"] += 1

    def _latest_revision(self) -> int | None:
        return self.pending[-1][1] if self.pending else self.revision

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
        try:
            new = {s.name: PolySegment.from_message(s) for s in update.segments}
        except (PlanReferenceError, ValueError) as exc:
            reject("malformed", str(exc))
        # The reference must not jump where the update takes over.
        before = self._evaluate_at(update.valid_from)
        after = self._evaluate_at(update.valid_from, extra=new)
        for kind, (b, a, tol) in enumerate(zip(before, after, self.jump_tolerance, strict=True)):
            if b is None or a is None:
                continue
            if np.abs(a - b).max() > tol:
                reject("jump", f"{('position', 'velocity', 'acceleration')[kind]} differs by "
                               f"{np.abs(a - b).max():.3g} at {update.valid_from:.4f} s")
        self.pending.append((update.valid_from, update.revision, new))
        self.counters["updates_accepted"] += 1

    def _replaced(self, timeline: Timeline | None, new: dict[str, PolySegment],
                  names: tuple[str, ...]) -> Timeline | None:
        if timeline is None:
            return None
        segs = [new.get(s.name, s) if s.name in names else s for s in timeline.segments]
        return Timeline(sorted(segs, key=lambda s: s.t_start))

    def _evaluate_at(self, t: float, extra: dict[str, PolySegment] | None = None):
        robot, fingers = self.robot, self.fingers
        for _, _, new in self.pending:
            robot = self._replaced(robot, new, ROBOT_SEGMENTS)
            fingers = self._replaced(fingers, new, ("fingers",))
        if extra:
            robot = self._replaced(robot, extra, ROBOT_SEGMENTS)
            fingers = self._replaced(fingers, extra, ("fingers",))
        return robot.evaluate(t) if robot is not None else (None, None, None)

    def advance(self, now: float) -> None:
        """Apply every pending update whose valid-from time has come."""
        while self.pending and self.pending[0][0] <= now:
            _, revision, new = self.pending.pop(0)
            self.robot = self._replaced(self.robot, new, ROBOT_SEGMENTS)
            self.fingers = self._replaced(self.fingers, new, ("fingers",))
            self.revision = revision
            self.counters["updates_applied"] += 1

    def robot_reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(q_d, qd_d, qdd_d) at t, or None without a plan."""
        return None if self.robot is None else self.robot.evaluate(t)

    def finger_reference(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(q_h,d, qd_h,d) at t, or None without a finger plan (4.63b)."""
        if self.fingers is None:
            return None
        pos, vel, _ = self.fingers.evaluate(t)
        return pos, vel

    @property
    def t_end(self) -> float | None:
        """End [s] of the robot timeline."""
        return None if self.robot is None else self.robot.segments[-1].t_end
