"""Errors of the estimator package: one base class (``EstimatorError``)."""

from __future__ import annotations


class EstimatorError(Exception):
    """Base of every error raised by ``services.estimator`` (bad config or input)."""
