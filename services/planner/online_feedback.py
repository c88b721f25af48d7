"""The controller's revision feedback as of a sim time (deterministic lockstep, issue 19).

The online loop of a deterministic lockstep decides on the estimate stamped s only with
the feedback the controller gave up to s: it waits until the controller has answered
every revision it takes at or before s (a revision sent stamped r is taken at r +
:data:`common.sync.HANDLE_LOOKAHEAD`), and then uses the newest feedback stamped at or
before s, whatever came later.
"""

from __future__ import annotations

import threading
from collections import deque

__all__ = ["SyncFeedback"]

_EPS = 1e-9


class SyncFeedback:
    """The controller's (accepted, seen) by the sim time of its answer."""

    def __init__(self, keep: int = 512) -> None:
        self._cv = threading.Condition()
        self._acks: deque[tuple[float, int, int]] = deque(maxlen=keep)  # (stamp, acc., seen)
        self._taken_at: dict[int, float] = {}  # revision -> [s sim] the controller takes it
        self._answered: set[int] = set()  # revisions the controller answered

    def reset(self) -> None:
        """Forget everything (a new plan: a new chain of revisions)."""
        with self._cv:
            self._acks.clear()
            self._taken_at.clear()
            self._answered.clear()

    def add(self, stamp: float, accepted: int, seen: int,
            handled: int | None = None) -> None:
        """The controller's answer on revision ``handled``, stamped with the step it took
        it at [s sim] (its periodic reports, sent at wall-clock times, are not used)."""
        with self._cv:
            self._acks.append((stamp, accepted, seen))
            if handled is not None:
                self._answered.add(handled)
            self._cv.notify_all()

    def sent(self, revision: int, taken_at: float) -> None:
        """A revision went out that the controller takes at ``taken_at`` [s sim]."""
        with self._cv:
            self._taken_at[revision] = taken_at

    def at(self, stamp: float, timeout: float) -> tuple[tuple[int, int] | None, bool]:
        """((accepted, seen) as of ``stamp`` [s sim] or None, whether every revision taken
        by then was answered within ``timeout`` [s wall])."""
        with self._cv:
            due = [r for r, t in self._taken_at.items() if t <= stamp + _EPS]
            complete = True
            if due:
                complete = self._cv.wait_for(lambda: all(r in self._answered for r in due),
                                             timeout=timeout)
                for r in due:
                    self._taken_at.pop(r, None)
            fb = None  # the newest stamped at or before ``stamp`` (the last of a step)
            for t, accepted, seen in self._acks:
                if t <= stamp + _EPS:
                    fb = (accepted, seen)
            return fb, complete
