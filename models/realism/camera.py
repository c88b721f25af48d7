"""Camera part of the realism profile (issue 13, item 1).

Owner: the camera sensor model (``services.sim`` sensor path) and the vision service's
calibration. Values are of the class of the thesis' camera (Basler avA1000-100gc,
1024 x 1024, global shutter, GigE); each field's source or reason is in docs/models.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np


@dataclass(frozen=True)
class CameraDraw:
    """Per-episode camera values."""

    lighting_gain: float = 1.0  # [-] scene brightness relative to nominal


@dataclass(frozen=True)
class CameraRealism:
    """Switches and values of the camera effects."""

    SWITCHES: ClassVar[tuple[str, ...]] = ("noise", "blur", "latency", "distortion",
                                           "calibration", "lighting")

    noise: bool = True  # shot + read noise
    blur: bool = True  # motion blur from the camera's motion during the exposure
    latency: bool = True  # delivery latency after the exposure
    distortion: bool = True  # lens distortion in the rendered image
    calibration: bool = True  # vision works with calibrated (not true) intrinsics
    lighting: bool = True  # per-episode lighting

    lighting_range: tuple[float, float] = (0.8, 1.2)  # [-] uniform gain range

    def draw(self, rng: np.random.Generator) -> CameraDraw:
        """This episode's camera values (neutral for the effects that are off)."""
        gain = float(rng.uniform(*self.lighting_range))
        return CameraDraw(lighting_gain=gain if self.lighting else 1.0)
