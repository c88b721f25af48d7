"""The heartbeat of a node: its ``Status`` on ``status/<service>``, throttled in wall time.

A node either calls :meth:`Heartbeat.beat` from its own loop (at most one status per
``period`` [s wall] goes out) or lets :meth:`Heartbeat.start` run a thread that beats
every ``period``; :meth:`Heartbeat.publish` sends at once (revision feedback, the last
status at shutdown). Publishing is best effort: a failure is logged, never raised into
the node. :func:`subscription_counters` turns a subscription's
:class:`~common.bus.TopicCounters` into heartbeat counters.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from common.bus import BusLike, TopicCounters
from schemas import topics
from schemas.system import Status

__all__ = ["Heartbeat", "subscription_counters"]

log = logging.getLogger(__name__)


def subscription_counters(c: TopicCounters, prefix: str = "") -> dict[str, int]:
    """Heartbeat counters of one subscription: ``<prefix>received``, ``..._decode_errors``
    (and per reason ``..._decode_errors_<reason>``), ``..._gaps``, ``..._callback_errors``."""
    out = {f"{prefix}received": c.received, f"{prefix}decode_errors": c.decode_errors,
           f"{prefix}gaps": c.gaps, f"{prefix}callback_errors": c.callback_errors}
    out.update({f"{prefix}decode_errors_{reason}": n
                for reason, n in c.decode_errors_by_reason.items()})
    return out


class Heartbeat:
    """Publishes ``status()`` on ``status/<service>`` stamped ``stamp()`` [s sim]."""

    def __init__(self, bus: BusLike, service: str, status: Callable[[], Status],
                 stamp: Callable[[], float], period: float) -> None:
        self.period = period  # [s wall]
        self._status = status
        self._stamp = stamp
        self._pub = bus.publisher(topics.STATUS.resolve(service=service))
        self._lock = threading.Lock()
        self._last = -float("inf")  # [s monotonic] of the last throttled beat
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def publish(self, status: Status | None = None) -> None:
        """Send ``status`` (default: the node's current one) now, unthrottled."""
        try:
            self._pub.put(self._status() if status is None else status, stamp=self._stamp())
        except Exception:  # the heartbeat must never kill the node
            log.exception("heartbeat failed")

    def beat(self, force: bool = False) -> bool:
        """Publish if ``period`` has passed since the last beat (or ``force``)."""
        now = time.monotonic()
        with self._lock:
            if not force and now - self._last < self.period:
                return False
            self._last = now
        self.publish()
        return True

    def start(self, also: Callable[[], None] | None = None) -> None:
        """Beat every ``period`` on a thread (first beat at once) and call ``also()``
        after each beat, until :meth:`stop`."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, args=(also,), daemon=True,
                                        name="heartbeat")
        self._thread.start()

    def _loop(self, also: Callable[[], None] | None) -> None:
        while True:
            self.beat()
            if also is not None:
                try:
                    also()
                except Exception:
                    log.exception("heartbeat hook failed")
            left = self.period - (time.monotonic() - self._last)
            if self._stop.wait(max(left, 1e-3)):
                return

    def stop(self) -> None:
        """End the thread of :meth:`start` (no-op without one)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
