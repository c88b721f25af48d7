"""The updater's reference at one revision (what the online loop's rollback restores),
and the size of a pose change."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from models.trajectory import Segment
from services.planner.online.updater import OnlineUpdater

__all__ = ["Snapshot", "pose_change"]


@dataclass(frozen=True)
class Snapshot:
    """The updater's reference at one revision (what a rollback restores)."""

    segments: dict[str, Segment]
    pose_approach: np.ndarray
    pose_grasp: np.ndarray
    phi_approach: float  # [rad] grasp angles of segment 1 and of segments 2, 3
    phi_grasp: float
    # [m/s] the moving object's velocity of pose_approach and of pose_grasp (issue 17)
    velocity_approach: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_grasp: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def of(cls, up: OnlineUpdater) -> Snapshot:
        """The updater's state now (copies)."""
        return cls(dict(up.segments), up.pose_approach.copy(), up.pose_grasp.copy(),
                   up.phi_approach, up.phi_grasp, up.velocity_approach.copy(),
                   up.velocity_grasp.copy())

    def restore(self, up: OnlineUpdater) -> None:
        """Put this state back into the updater."""
        up.segments = dict(self.segments)
        up.pose_approach, up.pose_grasp = self.pose_approach.copy(), self.pose_grasp.copy()
        up.phi_approach, up.phi_grasp = self.phi_approach, self.phi_grasp
        up.velocity_approach = self.velocity_approach.copy()
        up.velocity_grasp = self.velocity_grasp.copy()


def pose_change(H_a: np.ndarray, H_b: np.ndarray) -> tuple[float, float]:
    """(|d_a - d_b| [m], |log3(R_a R_b')| [rad])."""
    return (float(np.linalg.norm(H_a[:3, 3] - H_b[:3, 3])),
            float(np.linalg.norm(pin.log3(H_a[:3, :3] @ H_b[:3, :3].T))))
