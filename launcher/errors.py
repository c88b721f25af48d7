"""The launcher's errors, under one base type."""

from __future__ import annotations


class LaunchError(Exception):
    """The run could not be carried out (a service did not come up, a query failed)."""


class SupervisorError(LaunchError):
    """A service could not be started or kept running."""
