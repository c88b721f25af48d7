"""An in-memory bus for node tests: :class:`MemoryBus` on a shared :class:`MemoryNetwork`.

Same keys, envelope and wire format as the Zenoh :class:`common.bus.session.Bus`
(every message is encoded and decoded through :mod:`schemas.wire`, so malformed input
is counted by the same :class:`~common.bus.endpoints.Subscription` code), but delivery
is synchronous: ``put`` calls the matching subscribers' callbacks in the caller's
thread before it returns, and ``query`` calls the queryable's handler in the caller's
thread. No sockets, no waiting for discovery. ``put_raw`` injects arbitrary bytes.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from common.bus.config import BusConfig
from common.bus.endpoints import (
    Publisher,
    Queryable,
    QueryRefusedError,
    Subscription,
    TopicCounters,
)
from common.bus.session import encode_request, sum_counters, tap_query
from common.errors import BusError, QueryError
from schemas.envelope import Envelope
from schemas.errors import DecodeError
from schemas.topics import QUERY_REPLY_SUFFIX, QuerySpec, TopicSpec
from schemas.wire import decode

__all__ = ["MemoryBus", "MemoryNetwork", "key_matches"]


def key_matches(pattern: str, key: str) -> bool:
    """Whether ``key`` matches the key expression ``pattern`` (``*``: one chunk)."""
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(a in ("*", b) for a, b in zip(p, k, strict=True))


class MemoryNetwork:
    """The shared medium of several :class:`MemoryBus` (one per simulated process)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscriptions: list[Subscription[Any]] = []
        self._queryables: list[Queryable[Any, Any]] = []

    def bus(self, source: str, run_id: str = "memory") -> MemoryBus:
        """A bus of process ``source`` on this network."""
        return MemoryBus(BusConfig(run_id=run_id, source=source), self)

    def add(self, endpoint: Subscription[Any] | Queryable[Any, Any]) -> None:
        with self._lock:
            target = (self._subscriptions if isinstance(endpoint, Subscription)
                      else self._queryables)
            target.append(endpoint)

    def remove(self, endpoint: Subscription[Any] | Queryable[Any, Any]) -> None:
        with self._lock:
            for target in (self._subscriptions, self._queryables):
                if endpoint in target:
                    target.remove(endpoint)

    def subscribers(self, key: str) -> list[Subscription[Any]]:
        """The subscriptions whose key expression matches ``key``."""
        with self._lock:
            return [s for s in self._subscriptions if key_matches(s.key, key)]

    def deliver(self, key: str, payload: bytes) -> None:
        """Hand ``payload`` to every matching subscription (in this thread)."""
        for sub in self.subscribers(key):
            sub.deliver(key, payload)

    def queryable(self, key: str) -> Queryable[Any, Any] | None:
        """The queryable serving ``key``, if any."""
        with self._lock:
            return next((q for q in self._queryables if key_matches(q.key, key)), None)


class _MemoryPublisher(Publisher[Any]):
    def __init__(self, network: MemoryNetwork, key: str, topic: TopicSpec,
                 source: str) -> None:
        super().__init__(None, key, topic, source)
        self._network = network

    def _send(self, data: bytes) -> None:
        self._network.deliver(self.key, data)

    def has_subscribers(self) -> bool:
        return bool(self._network.subscribers(self.key))

    def wait_for_subscribers(self, timeout: float) -> bool:
        return self.has_subscribers()

    def close(self) -> None:
        pass


class MemoryBus:
    """A :class:`common.bus.protocol.BusLike` on a :class:`MemoryNetwork` (module doc)."""

    def __init__(self, config: BusConfig, network: MemoryNetwork | None = None) -> None:
        self.config = config
        self.network = network if network is not None else MemoryNetwork()
        self.prefix = f"{config.root}/{config.run_id}"
        self._lock = threading.Lock()
        self._query_seq = 0
        self._subscriptions: list[Subscription[Any]] = []
        self._closeables: list[Any] = []
        #: (key, frame) of every query's request and reply (as ``Bus.query_tap``)
        self.query_tap: Callable[[str, bytes], None] | None = None

    def __enter__(self) -> MemoryBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def key(self, suffix: str) -> str:
        """Full key of a suffix under this run's namespace."""
        return f"{self.prefix}/{suffix}"

    def publisher(self, topic: TopicSpec) -> Publisher[Any]:
        """A typed publisher; template topics must be resolved first."""
        if topic.is_template:
            raise BusError(f"resolve the template key {topic.key!r} before publishing")
        pub = _MemoryPublisher(self.network, self.key(topic.key), topic, self.config.source)
        self._closeables.append(pub)
        return pub

    def subscribe(self, topic: TopicSpec,
                  callback: Callable[[Envelope, Any], None]) -> Subscription[Any]:
        """``callback(envelope, msg)`` for every decoded message of ``topic``."""
        sub: Subscription[Any] = Subscription(None, self.key(topic.pattern), topic, callback)
        self.network.add(sub)
        self._subscriptions.append(sub)
        self._closeables.append(sub)
        return sub

    def counters(self) -> dict[str, TopicCounters]:
        """Counter snapshots of every subscription, by full key (summed per key)."""
        return sum_counters(self._subscriptions)

    def queryable(self, spec: QuerySpec,
                  handler: Callable[[Envelope, Any], Any]) -> Queryable[Any, Any]:
        """Serve ``spec`` (the handler runs in the querying thread)."""
        qbl: Queryable[Any, Any] = Queryable(None, self.key(spec.key), spec, handler,
                                             self.config.source)
        self.network.add(qbl)
        self._closeables.append(qbl)
        return qbl

    def query(self, spec: QuerySpec, request: Any, *, stamp: float = 0.0,
              timeout: float | None = None) -> tuple[Envelope, Any]:
        """The ``(envelope, reply)`` of the queryable, or :class:`QueryError` (no
        queryable, an error reply, an undecodable reply)."""
        with self._lock:
            seq = self._query_seq
            self._query_seq += 1
        data = encode_request(spec, request, stamp=stamp, seq=seq, source=self.config.source)
        return self.query_raw(spec, data)

    def query_raw(self, spec: QuerySpec, payload: bytes) -> tuple[Envelope, Any]:
        """:meth:`query` with an already encoded (or malformed) request."""
        key = self.key(spec.key)
        qbl = self.network.queryable(key)
        if qbl is None:
            raise QueryError(f"query {key} failed: no queryable")
        tap_query(self.query_tap, spec.key, payload)
        try:
            frame = qbl.respond(payload)
            answer = decode(frame, spec.reply_type)
        except QueryRefusedError as exc:
            raise QueryError(f"query {key} failed: {exc}") from None
        except DecodeError as exc:
            raise QueryError(f"query {key} failed: undecodable reply: {exc}") from None
        tap_query(self.query_tap, spec.key + QUERY_REPLY_SUFFIX, frame)
        return answer

    def put_raw(self, suffix: str, payload: bytes) -> None:
        """Deliver arbitrary bytes on ``<namespace>/<suffix>`` (malformed-input tests)."""
        self.network.deliver(self.key(suffix), payload)

    def close(self) -> None:
        """Leave the network (idempotent)."""
        while self._closeables:
            item = self._closeables.pop()
            if isinstance(item, (Subscription, Queryable)):
                self.network.remove(item)
            item.close()
