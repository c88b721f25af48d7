"""How a bus session is opened: :class:`BusConfig` and its Zenoh config.

All keys live under ``<root>/<run_id>/`` (default root ``dyngrasp``). Endpoints are
explicit (``tcp/127.0.0.1:<port>``) and multicast scouting is off by default; gossip
stays on so that peers which all connect to one listener also find each other.
Loopback (or Unix-socket) endpoints only, unless ``allow_remote`` is set. The
access-control fields are opt-in (see :mod:`common.bus.security`).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from common.errors import BusConfigError

__all__ = ["KEY_CHUNK", "BusConfig"]

_LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "[::1]"}
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/(.+?)(?::(\d+))?$")
#: one chunk of a key (run id, root, source) or a user name
KEY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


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
    #: [ms] a peer's first wait before it dials a ``connect`` endpoint again (Zenoh's
    #: default: 1000, growing to 4000); the control link dials a sim that may restart
    connect_retry_ms: int | None = None
    # access control, all opt-in (None: plain session, as in the unit tests)
    user: str | None = None  # usrpwd user this session authenticates as
    password: str | None = field(default=None, repr=False)
    dictionary_file: str | None = None  # "user:password" lines of the peers it accepts
    access_control_file: str | None = None  # Zenoh config file with access_control

    def __post_init__(self) -> None:
        for name in ("run_id", "root", "source"):
            value = getattr(self, name)
            if not isinstance(value, str) or not KEY_CHUNK.match(value):
                raise BusConfigError(f"{name} must match {KEY_CHUNK.pattern}, got {value!r}")
        if (self.user is None) != (self.password is None):
            raise BusConfigError("user and password go together")
        if self.user is not None and not KEY_CHUNK.match(self.user):
            raise BusConfigError(f"user must match {KEY_CHUNK.pattern}, got {self.user!r}")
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
            local = match.group(1) == "unixsock-stream"  # a socket file: this host only
            if not (self.allow_remote or local or host in _LOOPBACK_HOSTS):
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
        if self.connect_retry_ms is not None:
            ms = int(self.connect_retry_ms)
            conf.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": ms, "period_max_ms": 4 * ms, "period_increase_factor": 2}))
        if self.user is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password))
        if self.dictionary_file is not None:
            conf.insert_json5("transport/auth/usrpwd/dictionary_file",
                              json.dumps(str(self.dictionary_file)))
        return conf
