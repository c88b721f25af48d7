"""The online updates on the wire, with the injected update faults (``common.faults``,
planner kinds, active at the estimate's sim time t_act): ``update_stale`` (each update
is followed by a copy with a new revision on a base older than the plan: the controller
must reject it as stale), ``update_reorder`` (an update is held back and published
after the next one, or, when no next one comes within ``REORDER_HOLD_S``, late: past
its valid-from time, as a delayed message would be; the controller refuses it as past
and that feedback makes the loop redo it, where an update held forever, the last of a
plan, would leave the loop waiting for it), ``update_duplicate`` (every update is
published twice)."""

from __future__ import annotations

from collections.abc import Callable

from common.faults import Fault, active
from schemas.planning import TrajectoryUpdate

__all__ = ["REORDER_HOLD_S", "UpdateWire"]

REORDER_HOLD_S = 0.3  # [s sim] update_reorder holds an update at most this long


class UpdateWire:
    """Puts the loop's updates on ``publisher`` with the faults applied; counts into the
    loop's ``counters``; ``on_sent(revision, stamp)`` hears of every revision put."""

    def __init__(self, publisher, faults: list[Fault], counters: dict[str, int],
                 next_revision: Callable[[], int], plan_revision: Callable[[], int],
                 on_sent: Callable[[int, float], None]) -> None:
        self._pub = publisher
        self.faults = faults
        self.counters = counters
        self.next_revision = next_revision
        self.plan_revision = plan_revision
        self.on_sent = on_sent
        self.held: TrajectoryUpdate | None = None  # update_reorder: sent after the next
        self._held_since = 0.0  # [s sim] when it was held back

    def drop_held(self) -> None:
        """Forget a held update (it was built on an abandoned chain or plan)."""
        self.held = None

    def release_held(self, t_act: float) -> None:
        """``update_reorder``: an update held back for ``REORDER_HOLD_S`` with no next one
        to swap it with goes out late instead of never, as a delayed message would: past
        its valid-from time, so the controller refuses it as past, and that feedback lets
        the loop redo it instead of waiting for it forever."""
        if self.held is not None and t_act - self._held_since >= REORDER_HOLD_S:
            msg, self.held = self.held, None
            self._put_with_copies(msg, t_act)
            self.counters["fault_released_late"] += 1

    def emit(self, msg: TrajectoryUpdate, t_act: float) -> None:
        """Publish an update, with the injected wire faults applied."""
        if self.held is not None:  # update_reorder: the held one goes after this one
            batch, self.held = [msg, self.held], None
        elif active(self.faults, "update_reorder", t_act):
            self.held, self._held_since = msg, t_act
            self.counters["fault_reordered"] += 1
            return
        else:
            batch = [msg]
        for m in batch:
            self._put_with_copies(m, t_act)

    def _put_with_copies(self, m: TrajectoryUpdate, t_act: float) -> None:
        """Put one update, with the duplicate and stale copies of the faults."""
        self.on_sent(m.revision, t_act)
        self._pub.put(m, stamp=t_act)
        if active(self.faults, "update_duplicate", t_act):
            self._pub.put(m, stamp=t_act)
            self.counters["fault_duplicates"] += 1
        if active(self.faults, "update_stale", t_act):
            # a fresh revision on a base before the current plan: never current
            old = max(self.plan_revision() - 1, 0)
            copy = m.model_copy(update={"revision": max(self.next_revision(), old + 1),
                                        "base_revision": old})
            self.on_sent(copy.revision, t_act)
            self._pub.put(copy, stamp=t_act)
            self.counters["fault_stale_copies"] += 1
