"""Object and estimation part of the realism profile (issue 13, items 3-5).

Owner: the sim's grasp object (mass, friction, marker print positions), the estimator's
noise model and the planner's online updates. Each field's source or reason is in
docs/models.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from models.grasp_object import MARKER_CENTRES


@dataclass(frozen=True)
class ObjectDraw:
    """Per-episode object values."""

    mass_scale: float = 1.0  # [-]
    friction_scale: float = 1.0  # [-]
    #: per marker (sorted ids of ``models.grasp_object.MARKER_CENTRES``) the print
    #: offset (dx_o, dz_o) [m] of its centre in its plane (the base's top face y_o =
    #: const); () or zeros: printed at the nominal position
    marker_offsets_m: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class ObjectRealism:
    """Switches and values of the object, estimation and update effects."""

    SWITCHES: ClassVar[tuple[str, ...]] = ("mass", "friction", "marker_print",
                                           "online_updates")

    mass: bool = True  # object mass perturbed
    friction: bool = True  # object friction perturbed
    marker_print: bool = True  # markers printed off their nominal positions
    online_updates: bool = True  # the planner's online updates (Sec. 4.3); off: offline only

    # CHOSEN (docs/models.md): the object's mass (and inertia, same density) +-10 %, its
    # lateral friction +-20 %; the sim applies both at reset (services.sim.world)
    mass_range: tuple[float, float] = (0.9, 1.1)  # [-]
    friction_range: tuple[float, float] = (0.8, 1.2)  # [-]
    #: [m] std of each marker centre's print offset per in-plane axis: printing and
    #: gluing tolerance of a hand-glued paper marker (docs/models.md, issue 13)
    marker_print_sigma: float = 0.3e-3

    def draw(self, rng: np.random.Generator) -> ObjectDraw:
        """This episode's object values (neutral for the effects that are off)."""
        m = float(rng.uniform(*self.mass_range))
        f = float(rng.uniform(*self.friction_range))
        # drawn whether on or off, after mass and friction: their values do not change
        offsets = rng.normal(0.0, self.marker_print_sigma, (len(MARKER_CENTRES), 2))
        if not self.marker_print:
            offsets = np.zeros_like(offsets)
        return ObjectDraw(mass_scale=m if self.mass else 1.0,
                          friction_scale=f if self.friction else 1.0,
                          marker_offsets_m=tuple((float(a), float(b)) for a, b in offsets))
