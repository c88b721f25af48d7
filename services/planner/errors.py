"""Errors of the planner package: one base class (``PlannerError``)."""

from __future__ import annotations


class PlannerError(Exception):
    """Base class of every error raised by ``services.planner``."""


class ProblemFailedError(PlannerError):
    """One planning problem (thesis number ``problem``) found no acceptable solution.

    Carries what the node needs for a typed failure reply: the problem number, a human
    reason, and the solver statistics of every problem run so far.
    """

    def __init__(self, problem: str, reason: str, stats: list | None = None) -> None:
        super().__init__(f"problem ({problem}) failed: {reason}")
        self.problem = problem
        self.reason = reason
        self.stats = list(stats or [])


class IKError(PlannerError):
    """The numerical inverse kinematics of a hand pose did not converge."""
