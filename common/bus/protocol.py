"""What a service node needs of a bus: :class:`BusLike`, satisfied by the Zenoh
:class:`common.bus.session.Bus` and by the in-memory
:class:`common.bus.memory.MemoryBus` of the node tests."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from common.bus.config import BusConfig
from common.bus.endpoints import Publisher, Queryable, Subscription, TopicCounters
from schemas.envelope import Envelope
from schemas.topics import QuerySpec, TopicSpec

__all__ = ["BusLike"]


@runtime_checkable
class BusLike(Protocol):
    """Namespaced, typed pub/sub and queries (see :class:`common.bus.session.Bus`)."""

    config: BusConfig

    def key(self, suffix: str) -> str:
        """Full key of a suffix under this run's namespace."""
        ...

    def publisher(self, topic: TopicSpec) -> Publisher[Any]:
        """A typed publisher of a resolved topic."""
        ...

    def subscribe(self, topic: TopicSpec,
                  callback: Callable[[Envelope, Any], None]) -> Subscription[Any]:
        """``callback(envelope, msg)`` for every decoded message of ``topic``."""
        ...

    def queryable(self, spec: QuerySpec,
                  handler: Callable[[Envelope, Any], Any]) -> Queryable[Any, Any]:
        """Serve ``spec`` with ``handler(envelope, request) -> reply``."""
        ...

    def query(self, spec: QuerySpec, request: Any, *, stamp: float = 0.0,
              timeout: float | None = None) -> tuple[Envelope, Any]:
        """The first valid ``(envelope, reply)`` to ``request``, or ``QueryError``."""
        ...

    def counters(self) -> dict[str, TopicCounters]:
        """Counter snapshots of every subscription, by full key."""
        ...

    def close(self) -> None:
        """Undeclare everything (idempotent)."""
        ...
