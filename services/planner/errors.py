"""Errors of the planner package: one base class (``PlannerError``)."""

from __future__ import annotations


class PlannerError(Exception):
    """Base class of every error raised by ``services.planner``."""


class IKError(PlannerError):
    """The inverse kinematics of a hand pose found no solution.

    ``distance`` [m]: how far the wrist point lies outside the reach shell (0 inside it
    or unknown); ``limit_violation`` [rad]: the least joint-limit excess of any solution
    when known, else NaN (the closed form leaves it on ``__cause__``, a
    ``models.ik.Unreachable`` that computes it on access; the numerical IK does not know
    it).
    """

    def __init__(self, message: str, distance: float = float("nan"),
                 limit_violation: float = float("nan")) -> None:
        super().__init__(message)
        self.distance = float(distance)
        self.limit_violation = float(limit_violation)
