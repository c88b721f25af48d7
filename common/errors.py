"""Errors of the shared runtime helpers: every one derives from :class:`CommonError`."""

from __future__ import annotations


class CommonError(Exception):
    """Base of every error raised by :mod:`common`."""


class BusError(CommonError):
    """Base of every error raised by :mod:`common.bus`."""


class BusConfigError(BusError):
    """An invalid bus configuration (endpoint, namespace, mode)."""


class QueryError(BusError):
    """A query got no usable reply: timeout, error reply, or undecodable reply."""


class FaultSpecError(CommonError, ValueError):
    """A fault spec does not follow ``KIND[:ARG]@T0[-T1]`` (:mod:`common.faults`)."""
