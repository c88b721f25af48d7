"""Errors of the shared runtime helpers."""

from __future__ import annotations


class BusError(Exception):
    """Base of every error raised by :mod:`common.bus`."""


class BusConfigError(BusError):
    """An invalid bus configuration (endpoint, namespace, mode)."""


class QueryError(BusError):
    """A query got no usable reply: timeout, error reply, or undecodable reply."""
