"""The Zenoh bus: a session from a small config, namespaced typed pub/sub and queries.

All keys live under ``<root>/<run_id>/`` (default root ``dyngrasp``). Endpoints are
explicit (``tcp/127.0.0.1:<port>``) and multicast scouting is off by default; gossip
stays on so that peers which all connect to one listener also find each other.
Loopback endpoints only, unless ``allow_remote`` is set.

Access control is opt-in: ``user``/``password`` authenticate the session (Zenoh
``transport/auth/usrpwd``), ``dictionary_file`` lists the users a listening session
accepts, and ``access_control_file`` (a Zenoh config file with an ``access_control``
section, ``deploy/access_control.json5``) filters what each authenticated user may send.
The secured deployment (:class:`Deployment`, :func:`stack_deployment`) makes launch.py's
session the router that enforces it and every service a client of that router
(``--zenoh-mode client --zenoh-auth PATH``); see docs/deployment.md.

Close the bus (``with Bus(conf) as bus:``): an open Zenoh session can hang interpreter
exit, so the bus also closes itself at exit as a last resort.

Subscriber callbacks run on Zenoh threads: a malformed message or a raising callback is
counted (see :class:`TopicCounters`) and logged, never raised into Zenoh.
"""

from __future__ import annotations

import argparse
import atexit
import json
import logging
import os
import queue
import re
import secrets
import shutil
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from common.errors import BusConfigError, BusError, QueryError
from schemas.envelope import Envelope
from schemas.errors import DecodeError, SchemaError
from schemas.topics import Congestion, Priority, QuerySpec, Reliability, TopicSpec
from schemas.wire import decode, encode

__all__ = [
    "DEFAULT_ACCESS_CONTROL", "STACK_USERS", "Bus", "BusConfig", "BusError", "Credentials",
    "Deployment", "QueryError", "TopicCounters", "add_deployment_arguments",
    "deployment_options", "stack_deployment",
]

log = logging.getLogger(__name__)

M = TypeVar("M")
R = TypeVar("R")

_LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "[::1]"}
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/(.+?)(?::(\d+))?$")
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")

_CONGESTION = {Congestion.BLOCK: zenoh.CongestionControl.BLOCK,
               Congestion.DROP: zenoh.CongestionControl.DROP}
_RELIABILITY = {Reliability.RELIABLE: zenoh.Reliability.RELIABLE,
                Reliability.BEST_EFFORT: zenoh.Reliability.BEST_EFFORT}
_PRIORITY = {p: getattr(zenoh.Priority, p.name) for p in Priority}

#: the Zenoh users of one stack: each service authenticates as its own name
STACK_USERS = ("launch", "sim", "vision", "estimator", "planner", "controller")
#: the access-control config the default deployment ships (rules per user, see the file)
DEFAULT_ACCESS_CONTROL = Path(__file__).resolve().parents[1] / "deploy" / "access_control.json5"


@dataclass(frozen=True)
class BusConfig:
    """How to open the session and where the keys live."""

    run_id: str  # namespace of this run: keys are <root>/<run_id>/...
    source: str  # name of this process, written into every envelope
    listen: tuple[str, ...] = ()  # e.g. ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    mode: str = "peer"  # "peer", "client"; "router" only with access_control_file
    multicast_scouting: bool = False
    gossip: bool = True
    allow_remote: bool = False  # permit non-loopback endpoints (several hosts)
    root: str = "dyngrasp"
    query_timeout_s: float | None = None  # overrides QuerySpec.timeout_s when set
    # access control, all opt-in (None: plain session, as in the unit tests)
    user: str | None = None  # usrpwd user this session authenticates as
    password: str | None = field(default=None, repr=False)
    dictionary_file: str | None = None  # "user:password" lines of the peers it accepts
    access_control_file: str | None = None  # Zenoh config file with access_control

    def __post_init__(self) -> None:
        for name in ("run_id", "root", "source"):
            value = getattr(self, name)
            if not isinstance(value, str) or not _CHUNK.match(value):
                raise BusConfigError(f"{name} must match {_CHUNK.pattern}, got {value!r}")
        if (self.user is None) != (self.password is None):
            raise BusConfigError("user and password go together")
        if self.user is not None and not _CHUNK.match(self.user):
            raise BusConfigError(f"user must match {_CHUNK.pattern}, got {self.user!r}")
        for name in ("dictionary_file", "access_control_file"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise BusConfigError(f"{name} {path!r} is not a file")
        if self.mode not in ("peer", "client", "router"):
            raise BusConfigError(f"mode must be 'peer' or 'client', got {self.mode!r}")
        if self.mode == "router" and self.access_control_file is None:
            # the router exists to enforce the rules (Deployment); never a plain one
            raise BusConfigError("mode 'router' only with an access_control_file")
        for endpoint in (*self.listen, *self.connect):
            match = _ENDPOINT.match(endpoint)
            if match is None:
                raise BusConfigError(f"endpoint {endpoint!r} is not <proto>/<host>:<port>")
            host = match.group(2)
            if not self.allow_remote and host not in _LOOPBACK_HOSTS:
                raise BusConfigError(
                    f"endpoint {endpoint!r} is not loopback; set allow_remote=True "
                    f"to use several hosts (loopback hosts: {sorted(_LOOPBACK_HOSTS)})"
                )

    @classmethod
    def loopback(
        cls, run_id: str, source: str, *, listen_port: int | None = None,
        connect_ports: tuple[int, ...] = (), **kwargs: Any,
    ) -> BusConfig:
        """Loopback TCP config; ``listen_port=0`` lets the OS pick a port."""
        listen = () if listen_port is None else (f"tcp/127.0.0.1:{listen_port}",)
        connect = tuple(f"tcp/127.0.0.1:{p}" for p in connect_ports)
        return cls(run_id=run_id, source=source, listen=listen, connect=connect, **kwargs)

    def with_source(self, source: str) -> BusConfig:
        """The same bus for another process name."""
        return replace(self, source=source)

    def with_credentials(self, auth_file: str | os.PathLike[str]) -> BusConfig:
        """The same bus authenticating with a credentials file of :class:`Credentials`."""
        return replace(self, **Credentials.load(auth_file))

    @property
    def secured(self) -> bool:
        """Whether the session authenticates and enforces access control."""
        return self.user is not None and self.access_control_file is not None

    def to_zenoh(self) -> zenoh.Config:
        """The Zenoh session config (the access-control file, when set, is its base)."""
        try:
            conf = (zenoh.Config() if self.access_control_file is None
                    else zenoh.Config.from_file(self.access_control_file))
        except zenoh.ZError as exc:
            raise BusConfigError(f"bad access-control file {self.access_control_file}: "
                                 f"{exc}") from exc
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
        if self.user is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password))
        if self.dictionary_file is not None:
            conf.insert_json5("transport/auth/usrpwd/dictionary_file",
                              json.dumps(str(self.dictionary_file)))
        return conf


# ------------------------------------------------------------------ credentials

def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to a file readable by its owner only (mode 0600)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # also when the file existed with wider rights


@dataclass(frozen=True)
class Credentials:
    """Zenoh usrpwd credentials of one stack, as files in one private directory.

    ``<user>.json`` holds ``{"user", "password"}`` of one service
    (:meth:`BusConfig.with_credentials`, ``--zenoh-auth``); ``dictionary.txt`` holds a
    ``user:password`` line per user and goes to the router only, which is the one
    session that checks passwords. Passwords are random (``secrets``), files mode
    0600, the directory 0700; passwords never go on a command line (``ps`` shows it).
    """

    directory: Path
    users: tuple[str, ...]

    @property
    def dictionary_file(self) -> Path:
        """The file listing every user and password (for the router)."""
        return self.directory / "dictionary.txt"

    def auth_file(self, user: str) -> Path:
        """The credentials file of ``user``."""
        if user not in self.users:
            raise BusConfigError(f"no credentials for user {user!r} (have {self.users})")
        return self.directory / f"{user}.json"

    @classmethod
    def generate(cls, directory: str | os.PathLike[str],
                 users: tuple[str, ...] = STACK_USERS) -> Credentials:
        """Fresh random passwords for ``users``, written into ``directory``."""
        for user in users:
            if not _CHUNK.match(user):
                raise BusConfigError(f"user must match {_CHUNK.pattern}, got {user!r}")
        path = Path(directory).resolve()
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(path, 0o700)
        creds = cls(path, tuple(users))
        passwords = {u: secrets.token_urlsafe(24) for u in users}  # [A-Za-z0-9_-]: no ':'
        _write_private(creds.dictionary_file,
                       "".join(f"{u}:{p}\n" for u, p in passwords.items()))
        for user, password in passwords.items():
            _write_private(creds.auth_file(user),
                           json.dumps({"user": user, "password": password}) + "\n")
        return creds

    @staticmethod
    def load(auth_file: str | os.PathLike[str]) -> dict[str, str]:
        """The :class:`BusConfig` fields ``user``, ``password`` (and ``dictionary_file``
        when the file names one, relative to the file) of a credentials file."""
        try:
            data = json.loads(Path(auth_file).read_text())
            out = {k: str(data[k]) for k in ("user", "password")}
            if data.get("dictionary_file"):
                out["dictionary_file"] = str(Path(auth_file).resolve().parent
                                             / str(data["dictionary_file"]))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise BusConfigError(f"bad credentials file {auth_file}: {exc!r}") from None
        return out


@dataclass(frozen=True)
class Deployment:
    """A secured stack: one router enforcing the access control, services as clients.

    Zenoh's usrpwd authentication is one-way: the session that ACCEPTS a connection
    learns the user of the one that opened it, never the reverse. In a peer mesh half
    of the links would carry no identity, so the access rules (by user name) could not
    be applied to them. Here every service is a client of the router (launch.py's
    session): every link is accepted by the router, so every link has a user, and the
    router applies ``access_control_file`` to everything it forwards. Only the router
    holds the password dictionary.
    """

    credentials: Credentials
    access_control_file: Path = DEFAULT_ACCESS_CONTROL

    def cli_args(self, user: str) -> tuple[str, ...]:
        """Service arguments (:func:`add_deployment_arguments`) of a client ``user``."""
        return ("--zenoh-mode", "client", "--zenoh-auth", str(self.credentials.auth_file(user)))

    def bus_options(self, user: str) -> dict[str, Any]:
        """:class:`BusConfig` keyword arguments of a client session of ``user``."""
        return {"mode": "client", **Credentials.load(self.credentials.auth_file(user))}

    def router_options(self, user: str = "launch") -> dict[str, Any]:
        """:class:`BusConfig` keyword arguments of the router session."""
        return {"mode": "router", **Credentials.load(self.credentials.auth_file(user)),
                "dictionary_file": str(self.credentials.dictionary_file),
                "access_control_file": str(self.access_control_file)}


_DEPLOYMENTS: dict[str, Deployment] = {}
_DEPLOYMENTS_LOCK = threading.Lock()


def stack_deployment(run_id: str, users: tuple[str, ...] = STACK_USERS) -> Deployment:
    """The secured deployment of run ``run_id``, generated on first use.

    Credentials go into a private temporary directory that is removed when this
    process exits: they are only good for this run, so they are not left in the run
    folder (which gets copied and shared). Later calls for the same run return the same
    deployment, so launch.py's process table and its own session agree.
    """
    with _DEPLOYMENTS_LOCK:
        dep = _DEPLOYMENTS.get(run_id)
        if dep is None:
            directory = tempfile.mkdtemp(prefix=f"dyngrasp-{run_id}-zenoh-")
            atexit.register(shutil.rmtree, directory, ignore_errors=True)
            dep = Deployment(Credentials.generate(directory, users))
            _DEPLOYMENTS[run_id] = dep
        return dep


def add_deployment_arguments(parser: argparse.ArgumentParser) -> None:
    """The services' shared options for access control and several hosts."""
    group = parser.add_argument_group("deployment (docs/deployment.md)")
    group.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                       help="client: connect only to the router (secured deployment)")
    group.add_argument("--zenoh-auth", metavar="PATH", default=None,
                       help="Zenoh credentials file ({user, password}, mode 0600)")
    group.add_argument("--access-control", metavar="PATH", default=None,
                       help="Zenoh config file with access_control rules to enforce")
    group.add_argument("--allow-remote", action="store_true",
                       help="permit non-loopback endpoints (the stack on several hosts)")


def deployment_options(args: argparse.Namespace) -> dict[str, Any]:
    """:class:`BusConfig` keyword arguments from :func:`add_deployment_arguments`."""
    out: dict[str, Any] = {"allow_remote": bool(getattr(args, "allow_remote", False)),
                           "mode": getattr(args, "zenoh_mode", None) or "peer"}
    auth = getattr(args, "zenoh_auth", None)
    if auth is not None:
        out.update(Credentials.load(auth))
    acl = getattr(args, "access_control", None)
    if acl is not None:
        out["access_control_file"] = str(acl)
    return out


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


class Publisher(Generic[M]):
    """Typed publisher of one topic: numbers messages and wraps them in the envelope."""

    def __init__(self, bus: Bus, topic: TopicSpec) -> None:
        self.topic = topic
        self.key = bus.key(topic.key)
        self._source = bus.config.source
        self._seq = 0
        self._lock = threading.Lock()
        self._pub = bus.session.declare_publisher(
            self.key,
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
            self._pub.put(data)
            self._seq += 1
        return seq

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

    def __init__(
        self, bus: Bus, topic: TopicSpec, callback: Callable[[Envelope, M], None]
    ) -> None:
        self.topic = topic
        self.key = bus.key(topic.pattern)
        self._callback = callback
        self._counters = TopicCounters()
        self._last_seq: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()
        self._sub = bus.session.declare_subscriber(self.key, self._on_sample)

    @property
    def counters(self) -> TopicCounters:
        """A snapshot of the counters."""
        with self._lock:
            return self._counters.copy()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._handle(sample)
        except BaseException:  # last resort: nothing may escape into Zenoh
            log.exception("unexpected error in subscription %s", self.key)

    def _handle(self, sample: zenoh.Sample) -> None:
        c = self._counters
        try:
            envelope, msg = decode(sample.payload.to_bytes(), self.topic.msg_type)
        except DecodeError as exc:
            with self._lock:
                c.decode_errors += 1
                c.decode_errors_by_reason[exc.reason] = (
                    c.decode_errors_by_reason.get(exc.reason, 0) + 1
                )
                first = c.decode_errors == 1
            (log.warning if first else log.debug)("%s: dropped message: %s", self.key, exc)
            return
        stream = (str(sample.key_expr), envelope.source)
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
        self._sub.undeclare()


class Queryable(Generic[M, R]):
    """Serves one query key; the handler runs on a worker thread, not a Zenoh thread."""

    def __init__(
        self, bus: Bus, spec: QuerySpec, handler: Callable[[Envelope, M], R]
    ) -> None:
        self.spec = spec
        self.key = bus.key(spec.key)
        self.errors = 0  # undecodable requests and raising handlers
        self._source = bus.config.source
        self._handler = handler
        self._seq = 0
        self._queue: queue.Queue[zenoh.Query | None] = queue.Queue()
        self._worker = threading.Thread(target=self._serve, name=f"queryable {spec.key}",
                                        daemon=True)
        self._worker.start()
        self._qbl = bus.session.declare_queryable(self.key, self._queue.put)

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
            envelope, request = decode(
                b"" if payload is None else payload.to_bytes(), self.spec.request_type
            )
        except DecodeError as exc:
            self.errors += 1
            query.reply_err(f"bad request: {exc}")
            return
        try:
            reply = self._handler(envelope, request)
            data = encode(reply, stamp=envelope.stamp, seq=self._seq, source=self._source)
        except Exception as exc:
            self.errors += 1
            log.exception("%s: handler failed", self.key)
            query.reply_err(f"handler failed: {type(exc).__name__}: {exc}")
            return
        self._seq += 1
        query.reply(query.key_expr, data)

    def close(self) -> None:
        """Undeclare and stop the worker once queued queries are answered."""
        self._qbl.undeclare()
        self._queue.put(None)
        self._worker.join(timeout=5.0)


class Bus:
    """A Zenoh session with namespaced, typed helpers. Use as a context manager."""

    def __init__(self, config: BusConfig) -> None:
        self.config = config
        self.prefix = f"{config.root}/{config.run_id}"
        self._query_seq = 0
        self._lock = threading.Lock()
        self._subscriptions: list[Subscription[Any]] = []
        self._closeables: list[Any] = []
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
        pub: Publisher[Any] = Publisher(self, topic)
        self._closeables.append(pub)
        return pub

    def subscribe(
        self, topic: TopicSpec, callback: Callable[[Envelope, Any], None]
    ) -> Subscription[Any]:
        """Call ``callback(envelope, msg)`` for every decoded message of ``topic``.

        A template topic subscribes to its wildcard pattern (e.g. ``status/*``).
        """
        sub: Subscription[Any] = Subscription(self, topic, callback)
        self._subscriptions.append(sub)
        self._closeables.append(sub)
        return sub

    def counters(self) -> dict[str, TopicCounters]:
        """Counter snapshots of every subscription, by full key (summed per key)."""
        out: dict[str, TopicCounters] = {}
        for sub in self._subscriptions:
            snap = sub.counters
            if sub.key in out:
                acc = out[sub.key]
                for name in ("received", "decode_errors", "gaps", "out_of_order",
                             "callback_errors"):
                    setattr(acc, name, getattr(acc, name) + getattr(snap, name))
                for reason, n in snap.decode_errors_by_reason.items():
                    acc.decode_errors_by_reason[reason] = (
                        acc.decode_errors_by_reason.get(reason, 0) + n
                    )
            else:
                out[sub.key] = snap
        return out

    def queryable(
        self, spec: QuerySpec, handler: Callable[[Envelope, Any], Any]
    ) -> Queryable[Any, Any]:
        """Serve ``spec``: ``handler(envelope, request) -> reply`` of ``spec.reply_type``."""
        qbl: Queryable[Any, Any] = Queryable(self, spec, handler)
        self._closeables.append(qbl)
        return qbl

    def query(
        self, spec: QuerySpec, request: Any, *, stamp: float = 0.0,
        timeout: float | None = None,
    ) -> tuple[Envelope, Any]:
        """Send ``request`` and return the first valid ``(envelope, reply)``.

        Raises :class:`QueryError` on timeout, an error reply, or an undecodable reply.
        """
        if type(request) is not spec.request_type:
            raise BusError(f"{spec.key} takes {spec.request_type.__name__}, "
                           f"got {type(request).__name__}")
        with self._lock:
            seq = self._query_seq
            self._query_seq += 1
        try:
            data = encode(request, stamp=stamp, seq=seq, source=self.config.source)
        except SchemaError as exc:
            raise BusError(f"cannot encode request for {spec.key}: {exc}") from exc
        if timeout is None:
            timeout = self.config.query_timeout_s or spec.timeout_s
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
            try:
                return decode(reply.ok.payload.to_bytes(), spec.reply_type)
            except DecodeError as exc:
                errors.append(f"undecodable reply: {exc}")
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
