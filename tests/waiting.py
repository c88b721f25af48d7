"""Waiting by predicate: tests synchronise on what they await, never on a fixed sleep.

``wait_until(predicate, timeout, what)`` polls ``predicate`` every few milliseconds and
returns its first truthy value; on timeout the test fails with ``what`` and the last
value observed. For "X does not happen" a test sends X, then a positive marker that
travels the same path after it, waits for the marker and only then asserts on X.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TypeVar

import pytest

__all__ = ["HandledCounter", "LOADED_S", "OnlineLoopProbe", "POLL_S", "wait_until"]

T = TypeVar("T")

POLL_S = 0.005  #: [s] polling period
#: [s wall] the bound of a wait for what must come soon (a subscriber matching, a
#: message handled) on a machine loaded by two test workers and a process episode; a
#: wait returns as soon as its condition holds, so only a failure waits this long
LOADED_S = 20.0


def wait_until(predicate: Callable[[], T], timeout: float = 10.0, what: str = "condition",
               observe: Callable[[], object] | None = None, poll: float = POLL_S) -> T:
    """Poll ``predicate()`` until it returns a truthy value and return that value.

    Args:
        predicate: called without arguments; an exception it raises propagates.
        timeout: [s wall] how long to wait before failing the test.
        what: what is awaited, for the failure message.
        observe: what to report on timeout (default: the predicate's last value), e.g.
            the counters a boolean predicate looks at.
        poll: [s] sleep between two calls.

    Fails the test (``pytest.fail``) with ``what`` and the last observed value when
    ``timeout`` passes without a truthy result.
    """
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            seen = value if observe is None else observe()
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}; "
                        f"last observed: {seen!r}", pytrace=False)
        time.sleep(poll)


class HandledCounter:
    """Counts the messages a node's ``Subscription`` has handed to the node: its
    callback is wrapped, and ``n`` goes up once the callback has returned (the bus's
    own ``received`` counter goes up before the callback runs)."""

    def __init__(self, subscription) -> None:
        self._n = 0
        self._lock = threading.Lock()
        inner = subscription._callback

        def counted(env, msg) -> None:
            try:
                inner(env, msg)
            finally:
                with self._lock:
                    self._n += 1

        subscription._callback = counted

    @property
    def n(self) -> int:
        """Messages handled so far."""
        with self._lock:
            return self._n


class OnlineLoopProbe:
    """What a planner's ``OnlineUpdateLoop`` has handled, for waiting on it.

    It counts the estimates the loop's subscription has handed to the loop (after its
    callback returned) and reads the loop's state under the loop's own lock, which the
    worker holds from taking an estimate until that estimate's update is published or
    failed: so ``idle(n)`` holding means that the n estimates sent so far are consumed
    and their updates are on the wire (or counted as failed or skipped).
    """

    def __init__(self, loop) -> None:
        self.loop = loop
        self._handed = HandledCounter(loop._sub)

    @property
    def handed(self) -> int:
        """Estimates handed to the loop so far."""
        return self._handed.n

    def idle(self, n: int) -> bool:
        """All of the ``n`` estimates sent so far handled and the worker waiting."""
        if self.handed < n:
            return False
        with self.loop._cv:
            return self.loop._latest is None

    def emitted(self) -> int:
        """Update messages on the wire so far: the published ones, their injected
        copies, less one held back by ``update_reorder``."""
        with self.loop._cv:
            c = self.loop.counters
            held = self.loop.wire.held is not None
            return (c["updates_published"] + c["fault_duplicates"] + c["fault_stale_copies"]
                    - int(held))

    def feedback(self) -> tuple[int, int] | None:
        """The (accepted, seen) revisions of the controller's newest ack the loop has."""
        with self.loop._fb_lock:
            return self.loop._feedback
