"""Which plan the controller takes, and the revision feedback it reports. Pure.

A plan is taken when its first segment does not start in the past (the reference would
jump). A controller without a plan (restarted) also joins a plan already under way when
the plan's reference at ``now`` is where the arm is: within ``RESUME_TOLERANCE`` of the
measured state (the planner re-sends the current reference after a restart); further
off, the arm stays held. Online updates are judged by
:class:`services.controller.reference.Reference`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.planning import Plan
from services.controller.reference import PlanReferenceError, resume_mismatch

__all__ = ["RESUME_TOLERANCE", "PlanDecision", "plan_decision", "revision_counters"]

#: a plan under way is joined after a restart only this close to the measured state:
#: (position [rad], velocity [rad/s]); further off, the arm stays held
RESUME_TOLERANCE = (0.05, 0.5)
PAST_SLACK = 1e-6  # [s] a plan starting this little before now is not in the past


@dataclass(frozen=True)
class PlanDecision:
    """Whether a plan is taken; ``resumed``: joined while under way (module doc)."""

    accept: bool
    resumed: bool = False
    reason: str = ""  # why it is refused, or how it was joined


def plan_decision(plan: Plan, now: float | None, has_plan: bool,
                  q: np.ndarray | None, qd: np.ndarray | None,
                  tolerance: tuple[float, float] = RESUME_TOLERANCE) -> PlanDecision:
    """The decision on ``plan`` at sim time ``now`` [s] (None: no joint state yet) for a
    controller that ``has_plan`` or not, with the measured state q [rad], qd [rad/s]."""
    starts = [s.t_start for s in plan.segments]
    if not starts:
        return PlanDecision(False, reason="no segments")
    start = min(starts)
    if now is None or start >= now - PAST_SLACK:
        return PlanDecision(True)
    past = f"starts at {start} s, now {now} s"
    if has_plan or q is None or qd is None:
        return PlanDecision(False, reason=past)
    try:
        why = resume_mismatch(plan, now, q, qd, tolerance)
    except (PlanReferenceError, ValueError) as exc:
        why = str(exc)
    if why is not None:
        return PlanDecision(False, reason=f"{past}; cannot be resumed: {why}")
    return PlanDecision(True, resumed=True,
                        reason=f"resumed at t = {now:.3f} s (it started at {start:.3f} s)")


def revision_counters(accepted: int | None, active: int | None, seen: int | None
                      ) -> dict[str, int]:
    """The revision feedback as status counters (-1: none)."""
    return {"revision_accepted": -1 if accepted is None else accepted,
            "revision_active": -1 if active is None else active,
            "revision_seen": -1 if seen is None else seen}
