"""Typed endpoints of the bus: publisher, subscription, queryable, and their counters.

Every endpoint speaks the wire format of :mod:`schemas.wire` (one envelope, version
checks). The transport is Zenoh when the endpoint is made with a session; without one
(``session=None``) the same classes serve :class:`common.bus.memory.MemoryBus`, which
hands the bytes over in-process (:meth:`Subscription.deliver`, :meth:`Queryable.respond`).

Subscriber callbacks run on Zenoh threads: a malformed message or a raising callback is
counted (see :class:`TopicCounters`) and logged, never raised into Zenoh.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Generic, TypeVar

import zenoh

from common.errors import BusError
from schemas.envelope import Envelope
from schemas.errors import DecodeError, SchemaError
from schemas.topics import Congestion, Priority, QuerySpec, Reliability, TopicSpec
from schemas.wire import decode, encode

__all__ = ["Publisher", "Queryable", "QueryRefusedError", "Subscription", "TopicCounters"]

log = logging.getLogger(__name__)

M = TypeVar("M")
R = TypeVar("R")

_CONGESTION = {Congestion.BLOCK: zenoh.CongestionControl.BLOCK,
               Congestion.DROP: zenoh.CongestionControl.DROP}
_RELIABILITY = {Reliability.RELIABLE: zenoh.Reliability.RELIABLE,
                Reliability.BEST_EFFORT: zenoh.Reliability.BEST_EFFORT}
_PRIORITY = {p: getattr(zenoh.Priority, p.name) for p in Priority}


class QueryRefusedError(BusError):
    """A queryable answers with an error reply (bad request, failed handler)."""


@dataclass
class TopicCounters:
    """What a subscription saw. ``gaps`` counts missing messages, not gap events."""

    received: int = 0  # decoded and delivered
    decode_errors: int = 0
    decode_errors_by_reason: dict[str, int] = field(default_factory=dict)
    gaps: int = 0  # messages missing between consecutive seq of one source
    out_of_order: int = 0  # seq not above the last one (restart, duplicate): resyncs
    callback_errors: int = 0  # the user callback raised

    def copy(self) -> TopicCounters:
        """A snapshot."""
        return replace(self, decode_errors_by_reason=dict(self.decode_errors_by_reason))

    def add(self, other: TopicCounters) -> None:
        """Add ``other`` into these counters (several subscriptions of one key)."""
        for name in ("received", "decode_errors", "gaps", "out_of_order", "callback_errors"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        for reason, n in other.decode_errors_by_reason.items():
            self.decode_errors_by_reason[reason] = self.decode_errors_by_reason.get(reason, 0) + n


class Publisher(Generic[M]):
    """Typed publisher of one topic: numbers messages and wraps them in the envelope."""

    def __init__(self, session: zenoh.Session | None, key: str, topic: TopicSpec,
                 source: str) -> None:
        self.topic = topic
        self.key = key
        self._source = source
        self._seq = 0
        self._lock = threading.Lock()
        self._pub = None if session is None else session.declare_publisher(
            key,
            congestion_control=_CONGESTION[topic.congestion],
            priority=_PRIORITY[topic.priority],
            express=topic.express,
            reliability=_RELIABILITY[topic.reliability],
        )

    def put(self, msg: M, *, stamp: float, valid: bool = True) -> int:
        """Publish ``msg`` stamped with sim time ``stamp`` [s]; returns its seq."""
        if type(msg) is not self.topic.msg_type:
            raise BusError(
                f"{self.key} carries {self.topic.msg_type.__name__}, got {type(msg).__name__}"
            )
        with self._lock:
            seq = self._seq
            try:
                data = encode(msg, stamp=stamp, seq=seq, source=self._source, valid=valid)
            except SchemaError as exc:
                raise BusError(f"cannot encode for {self.key}: {exc}") from exc
            self._send(data)
            self._seq += 1
        return seq

    def _send(self, data: bytes) -> None:
        """Hand one encoded frame to the transport."""
        self._pub.put(data)

    def has_subscribers(self) -> bool:
        """Whether at least one matching subscriber is known."""
        return bool(self._pub.matching_status.matching)

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Block until a subscriber matches or ``timeout`` [s] passes (wall clock)."""
        done = threading.Event()
        listener = self._pub.declare_matching_listener(
            lambda status: done.set() if status.matching else None
        )
        try:
            return self.has_subscribers() or done.wait(timeout)
        finally:
            listener.undeclare()

    def close(self) -> None:
        """Undeclare the publisher."""
        self._pub.undeclare()


class Subscription(Generic[M]):
    """Typed subscription: decodes, tracks sequence per source, counts every failure."""

    def __init__(self, session: zenoh.Session | None, key: str, topic: TopicSpec,
                 callback: Callable[[Envelope, M], None]) -> None:
        self.topic = topic
        self.key = key  # the key expression (a template topic's wildcard pattern)
        self._callback = callback
        self._counters = TopicCounters()
        self._last_seq: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()
        self._sub = None if session is None else session.declare_subscriber(
            key, self._on_sample)

    @property
    def counters(self) -> TopicCounters:
        """A snapshot of the counters."""
        with self._lock:
            return self._counters.copy()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
        except BaseException:  # last resort: nothing may escape into Zenoh
            log.exception("unreadable sample in subscription %s", self.key)
            return
        self.deliver(key, payload)

    def deliver(self, key: str, payload: bytes) -> None:
        """Decode one payload that arrived on ``key``, count it and call back; never
        raises (a malformed payload or a raising callback is counted)."""
        try:
            self._handle(key, payload)
        except BaseException:  # last resort: nothing may escape into the transport
            log.exception("unexpected error in subscription %s", self.key)

    def _handle(self, key: str, payload: bytes) -> None:
        c = self._counters
        try:
            envelope, msg = decode(payload, self.topic.msg_type)
        except DecodeError as exc:
            with self._lock:
                c.decode_errors += 1
                c.decode_errors_by_reason[exc.reason] = (
                    c.decode_errors_by_reason.get(exc.reason, 0) + 1
                )
                first = c.decode_errors == 1
            (log.warning if first else log.debug)("%s: dropped message: %s", self.key, exc)
            return
        stream = (key, envelope.source)
        with self._lock:
            last = self._last_seq.get(stream)
            if last is not None:
                if envelope.seq > last + 1:
                    c.gaps += envelope.seq - last - 1
                elif envelope.seq <= last:
                    c.out_of_order += 1
            self._last_seq[stream] = envelope.seq
            c.received += 1
        try:
            self._callback(envelope, msg)
        except Exception:
            with self._lock:
                c.callback_errors += 1
                first = c.callback_errors == 1
            if first:
                log.exception("%s: callback raised", self.key)

    def close(self) -> None:
        """Undeclare the subscriber."""
        if self._sub is not None:
            self._sub.undeclare()


class Queryable(Generic[M, R]):
    """Serves one query key; with Zenoh the handler runs on a worker thread, not a
    Zenoh thread."""

    def __init__(self, session: zenoh.Session | None, key: str, spec: QuerySpec,
                 handler: Callable[[Envelope, M], R], source: str) -> None:
        self.spec = spec
        self.key = key
        self.errors = 0  # undecodable requests and raising handlers
        self._source = source
        self._handler = handler
        self._seq = 0
        self._queue: queue.Queue[zenoh.Query | None] = queue.Queue()
        self._worker: threading.Thread | None = None
        self._qbl = None
        if session is not None:
            self._worker = threading.Thread(target=self._serve, name=f"queryable {spec.key}",
                                            daemon=True)
            self._worker.start()
            self._qbl = session.declare_queryable(key, self._queue.put)

    def respond(self, payload: bytes) -> bytes:
        """The encoded reply to one encoded request; raises :class:`QueryRefusedError`
        with the error text of the reply when the request is bad or the handler fails."""
        try:
            envelope, request = decode(payload, self.spec.request_type)
        except DecodeError as exc:
            self.errors += 1
            raise QueryRefusedError(f"bad request: {exc}") from None
        try:
            reply = self._handler(envelope, request)
            data = encode(reply, stamp=envelope.stamp, seq=self._seq, source=self._source)
        except Exception as exc:
            self.errors += 1
            log.exception("%s: handler failed", self.key)
            raise QueryRefusedError(f"handler failed: {type(exc).__name__}: {exc}") from None
        self._seq += 1
        return data

    def _serve(self) -> None:
        while (query := self._queue.get()) is not None:
            try:
                self._answer(query)
            except Exception:
                log.exception("%s: failed to answer a query", self.key)
            finally:
                query.drop()

    def _answer(self, query: zenoh.Query) -> None:
        payload = query.payload
        try:
            data = self.respond(b"" if payload is None else payload.to_bytes())
        except QueryRefusedError as exc:
            query.reply_err(str(exc))
            return
        query.reply(query.key_expr, data)

    def close(self) -> None:
        """Undeclare and stop the worker once queued queries are answered."""
        if self._qbl is not None:
            self._qbl.undeclare()
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join(timeout=5.0)
