"""Offline planner (thesis Sec. 4.1-4.4): optimal grasp, four trajectories, verification.

Pure cores: ``grasp`` (4.7)-(4.17), ``nlp`` (builders of (4.19), (4.30), (4.44),
(4.46)), ``solver`` (build once / solve), ``interpolate`` (4.47)-(4.63), ``verify``
(1 kHz checks), ``planner`` (the pipeline). I/O: ``node`` (Zenoh queryable).
"""

from services.planner.config import PlannerConfig
from services.planner.errors import IKError, PlannerError, ProblemFailedError

__all__ = ["IKError", "PlannerConfig", "PlannerError", "ProblemFailedError"]
