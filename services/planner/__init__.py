"""Offline planner (thesis Sec. 4.1-4.4): optimal grasp, four trajectories, verification.

Pure cores: ``grasp`` (4.7)-(4.17), ``nlp`` (builders of (4.19), (4.30), (4.44),
(4.46)), ``solver`` (build once / solve), ``interpolate`` (4.47)-(4.63), ``verify``
(1 kHz checks), ``planner`` (the pipeline); ``online`` (Sec. 4.5, the QP (4.68)).
I/O: ``node`` (Zenoh queryable), ``online_node`` (the online update loop).
"""

from services.planner.config import PlannerConfig
from services.planner.errors import IKError, PlannerError

__all__ = ["IKError", "PlannerConfig", "PlannerError"]
