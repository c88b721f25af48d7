"""What one online update computed (Sec. 4.5): the outcome of ``OnlineUpdater``'s
updates, the whole new reference when it succeeded."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.trajectory import Segment

__all__ = ["UpdateOutcome"]


@dataclass
class UpdateOutcome:
    """What one update computed; ``segments`` is the whole new reference when ok."""

    ok: bool
    kind: str  # "approach", "grasp_retreat" or "swing" (segment 2 under way)
    reason: str = ""
    failure: str = ""  # "", "ik", "qp", "horizon", "verify"
    valid_from: float = float("nan")
    segments: dict[str, Segment] = field(default_factory=dict)
    changed: tuple[str, ...] = ()
    ddt: float = 0.0
    timings_ms: dict[str, float] = field(default_factory=dict)
    margins: dict[str, float] = field(default_factory=dict)
    pose: np.ndarray | None = None
    deviation: float = float("nan")  # max |dxi| of the (last) QP [rad, rad/s, rad/s^2, s]
    qp_method: str = ""  # "kkt" (condensed equality optimum) or "osqp" (an inequality active)
    phi_g: float = float("nan")  # [rad] the grasp angle the new reference is made for
    regrasped: bool = False  # phi_g re-selected: the moved grasp pose was out of reach
    ik_reason: str = ""  # why the IK at the old phi_g failed (when regrasped)
    velocity: np.ndarray | None = None  # [m/s] the moving object's, with ``pose``
