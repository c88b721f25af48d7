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

    def add(self, stamp: float, accepted: int, seen: int) -> tuple[int, int] | None:
        """One answer of the controller, stamped with its step [s sim]; returns the
        (accepted, seen) of the answer before it (None: the first)."""
        with self._cv:
            before = self._acks[-1][1:] if self._acks else None
            self._acks.append((stamp, accepted, seen))
            self._cv.notify_all()
            return before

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
                need = max(due)
                complete = self._cv.wait_for(
                    lambda: any(seen >= need for _, _, seen in self._acks), timeout=timeout)
                for r in due:
                    self._taken_at.pop(r, None)
            fb = None
            for t, accepted, seen in self._acks:
                if t <= stamp + _EPS:
                    fb = (accepted, seen)
            return fb, complete
