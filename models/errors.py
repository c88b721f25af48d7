"""The one base error of the models package: bad input to a pure model (a wrong shape,
a non-finite value, an unknown frame, a pose no joint vector reaches)."""

from __future__ import annotations

__all__ = ["ModelError"]


class ModelError(ValueError):
    """Base of every error raised by ``models`` (a ``ValueError``: the input was bad)."""
