"""Errors of the planner package: one base class (``PlannerError``)."""

from __future__ import annotations


class PlannerError(Exception):
    """Base class of every error raised by ``services.planner``."""


class IKError(PlannerError):
    """The numerical inverse kinematics of a hand pose did not converge."""
