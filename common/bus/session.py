"""The Zenoh bus: a session from a :class:`BusConfig`, namespaced typed pub/sub and
queries.

Close the bus (``with Bus(conf) as bus:``): an open Zenoh session can hang interpreter
exit, so the bus also closes itself at exit as a last resort.
"""

from __future__ import annotations

import atexit
import logging
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from common.bus.config import BusConfig
from common.bus.endpoints import Publisher, Queryable, Subscription, TopicCounters
from common.errors import BusError, QueryError
from schemas.envelope import Envelope
from schemas.errors import DecodeError, SchemaError
from schemas.topics import QUERY_REPLY_SUFFIX, QuerySpec, TopicSpec
from schemas.wire import decode, encode

__all__ = ["Bus", "encode_request", "sum_counters"]

log = logging.getLogger(__name__)


def sum_counters(subscriptions: list[Subscription[Any]]) -> dict[str, TopicCounters]:
    """Counter snapshots of ``subscriptions``, by key expression (summed per key)."""
    out: dict[str, TopicCounters] = {}
    for sub in subscriptions:
        snap = sub.counters
        if sub.key in out:
            out[sub.key].add(snap)
        else:
            out[sub.key] = snap
    return out


def encode_request(spec: QuerySpec, request: Any, *, stamp: float, seq: int,
                   source: str) -> bytes:
    """The checked, encoded request of a query."""
    if type(request) is not spec.request_type:
        raise BusError(f"{spec.key} takes {spec.request_type.__name__}, "
                       f"got {type(request).__name__}")
    try:
        return encode(request, stamp=stamp, seq=seq, source=source)
    except SchemaError as exc:
        raise BusError(f"cannot encode request for {spec.key}: {exc}") from exc


def tap_query(tap: Callable[[str, bytes], None] | None, key: str, frame: bytes) -> None:
    """Hand a query's request (under its key) or reply (under ``key`` +
    :data:`schemas.topics.QUERY_REPLY_SUFFIX`) to ``tap``; never raises: a tap must not
    fail a query."""
    if tap is None:
        return
    try:
        tap(key, frame)
    except Exception:
        log.debug("query tap failed for %s", key, exc_info=True)


class Bus:
    """A Zenoh session with namespaced, typed helpers. Use as a context manager."""

    def __init__(self, config: BusConfig) -> None:
        self.config = config
        self.prefix = f"{config.root}/{config.run_id}"
        self._query_seq = 0
        self._lock = threading.Lock()
        self._subscriptions: list[Subscription[Any]] = []
        self._closeables: list[Any] = []
        #: called with (key, frame) for every query's request when it is sent and for its
        #: reply when it is taken (the launcher's message log records them, issue 19)
        self.query_tap: Callable[[str, bytes], None] | None = None
        try:
            self.session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as exc:
            raise BusError(f"cannot open Zenoh session: {exc}") from exc
        # An open Zenoh session can hang interpreter exit: close it at the latest then.
        atexit.register(self.close)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def key(self, suffix: str) -> str:
        """Full key of a suffix under this run's namespace."""
        return f"{self.prefix}/{suffix}"

    def peers(self) -> list[str]:
        """Zenoh ids of the peers this session has a transport with (authenticated ones
        only when the peers require credentials)."""
        return [str(zid) for zid in self.session.info.peers_zid()]

    def publisher(self, topic: TopicSpec) -> Publisher[Any]:
        """A typed publisher; template topics must be resolved first."""
        if topic.is_template:
            raise BusError(f"resolve the template key {topic.key!r} before publishing")
        pub: Publisher[Any] = Publisher(self.session, self.key(topic.key), topic,
                                        self.config.source)
        self._closeables.append(pub)
        return pub

    def subscribe(
        self, topic: TopicSpec, callback: Callable[[Envelope, Any], None]
    ) -> Subscription[Any]:
        """Call ``callback(envelope, msg)`` for every decoded message of ``topic``.

        A template topic subscribes to its wildcard pattern (e.g. ``status/*``).
        """
        sub: Subscription[Any] = Subscription(self.session, self.key(topic.pattern), topic,
                                              callback)
        self._subscriptions.append(sub)
        self._closeables.append(sub)
        return sub

    def counters(self) -> dict[str, TopicCounters]:
        """Counter snapshots of every subscription, by full key (summed per key)."""
        return sum_counters(self._subscriptions)

    def queryable(
        self, spec: QuerySpec, handler: Callable[[Envelope, Any], Any]
    ) -> Queryable[Any, Any]:
        """Serve ``spec``: ``handler(envelope, request) -> reply`` of ``spec.reply_type``."""
        qbl: Queryable[Any, Any] = Queryable(self.session, self.key(spec.key), spec, handler,
                                             self.config.source)
        self._closeables.append(qbl)
        return qbl

    def query(
        self, spec: QuerySpec, request: Any, *, stamp: float = 0.0,
        timeout: float | None = None,
    ) -> tuple[Envelope, Any]:
        """Send ``request`` and return the first valid ``(envelope, reply)``.

        Raises :class:`QueryError` on timeout, an error reply, or an undecodable reply.
        """
        with self._lock:
            seq = self._query_seq
            self._query_seq += 1
        data = encode_request(spec, request, stamp=stamp, seq=seq, source=self.config.source)
        if timeout is None:
            timeout = self.config.query_timeout_s or spec.timeout_s
        tap_query(self.query_tap, spec.key, data)
        replies = self.session.get(
            self.key(spec.key), payload=data, timeout=timeout,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        errors: list[str] = []
        for reply in replies:
            if reply.ok is None:
                err = reply.err
                errors.append(err.payload.to_string() if err is not None else "unknown error")
                continue
            frame = reply.ok.payload.to_bytes()
            try:
                answer = decode(frame, spec.reply_type)
            except DecodeError as exc:
                errors.append(f"undecodable reply: {exc}")
                continue
            tap_query(self.query_tap, spec.key + QUERY_REPLY_SUFFIX, frame)
            return answer
        detail = "; ".join(errors) if errors else f"no reply within {timeout} s"
        raise QueryError(f"query {self.key(spec.key)} failed: {detail}")

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        while self._closeables:
            item = self._closeables.pop()
            try:
                item.close()
            except Exception:
                log.debug("error closing %r", item, exc_info=True)
        atexit.unregister(self.close)
        if not self.session.is_closed():
            self.session.close()
