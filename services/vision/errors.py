"""Errors of the vision package: one base class (``VisionError``)."""

from __future__ import annotations


class VisionError(Exception):
    """Base of every error raised by ``services.vision``."""
