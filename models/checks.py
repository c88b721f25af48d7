"""Input checks shared by the models and the services' pure cores."""

from __future__ import annotations

import numpy as np


def finite_vector(x: object, n: int, name: str,
                  error: type[Exception] = ValueError) -> np.ndarray:
    """``x`` as a float array of shape (n,); raises ``error`` naming ``name`` otherwise."""
    v = np.asarray(x, dtype=float)
    if v.shape != (n,):
        raise error(f"{name} must have shape ({n},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise error(f"{name} must be finite, got {v}")
    return v
