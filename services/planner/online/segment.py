"""One segment of the current reference (Sec. 4.5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.bspline import CubicBSpline

__all__ = ["SegState"]


@dataclass
class SegState:
    """One segment of the current reference: absolute start [s], duration [s], spline."""

    name: str
    t_start: float
    duration: float
    spline: CubicBSpline

    @property
    def t_end(self) -> float:
        return self.t_start + self.duration

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, u), each (7, len(t)), at absolute times t (4.63a)."""
        s = np.clip((np.asarray(t, dtype=float) - self.t_start) / self.duration, 0.0, 1.0)
        vals = self.spline.evaluate(s)
        return vals[:, 0:7].T, vals[:, 7:14].T, vals[:, 14:21].T
