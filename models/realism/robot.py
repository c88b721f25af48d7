"""Robot part of the realism profile (issue 13, item 2).

Owner: the sim's arm dynamics (flexible joints, friction, perturbed inertial
parameters) and the controller's inner loop and friction compensation. Each field's
source or reason is in docs/models.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np


@dataclass(frozen=True)
class RobotDraw:
    """Per-episode robot values (multipliers of the nominal model)."""

    hand_mass_scale: float = 1.0  # [-]
    camera_mass_scale: float = 1.0  # [-]


@dataclass(frozen=True)
class RobotRealism:
    """Switches and values of the robot effects."""

    SWITCHES: ClassVar[tuple[str, ...]] = ("flexible_joints", "friction",
                                           "friction_compensation", "inertia_mismatch")

    flexible_joints: bool = True  # (2.15)-(2.17) in the sim, (2.18) in the controller
    friction: bool = True  # viscous + Coulomb joint friction in the sim
    friction_compensation: bool = True  # the controller compensates its friction model
    inertia_mismatch: bool = True  # sim's masses/inertias differ from the controller's

    hand_camera_scale_range: tuple[float, float] = (0.8, 1.2)  # [-] +-10..20 %

    def draw(self, rng: np.random.Generator) -> RobotDraw:
        """This episode's robot values (neutral for the effects that are off)."""
        hand, cam = (float(v) for v in rng.uniform(*self.hand_camera_scale_range, size=2))
        if not self.inertia_mismatch:
            return RobotDraw()
        return RobotDraw(hand_mass_scale=hand, camera_mass_scale=cam)
