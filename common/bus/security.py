"""Access control of the bus: per-run credentials, the secured deployment, its options.

Access control is opt-in: ``user``/``password`` authenticate the session (Zenoh
``transport/auth/usrpwd``), ``dictionary_file`` lists the users a listening session
accepts, and ``access_control_file`` (a Zenoh config file with an ``access_control``
section, ``deploy/access_control.json5``) filters what each authenticated user may send.
The secured deployment (:class:`Deployment`, :func:`stack_deployment`) makes launch.py's
session the router that enforces it and every service a client of that router
(``--zenoh-mode client --zenoh-auth PATH``); see docs/deployment.md.
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import secrets
import shutil
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.bus.config import KEY_CHUNK
from common.errors import BusConfigError

__all__ = ["DEFAULT_ACCESS_CONTROL", "STACK_USERS", "Credentials", "Deployment",
           "add_deployment_arguments", "deployment_options", "stack_deployment",
           "write_private"]

#: the Zenoh users of one stack: each service authenticates as its own name
STACK_USERS = ("launch", "sim", "vision", "estimator", "planner", "controller")
#: the access-control config the default deployment ships (rules per user, see the file)
DEFAULT_ACCESS_CONTROL = Path(__file__).resolve().parents[2] / "deploy" / "access_control.json5"


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to a file readable by its owner only (mode 0600)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # also when the file existed with wider rights


@dataclass(frozen=True)
class Credentials:
    """Zenoh usrpwd credentials of one stack, as files in one private directory.

    ``<user>.json`` holds ``{"user", "password"}`` of one service
    (:meth:`Credentials.load`, ``--zenoh-auth``); ``dictionary.txt`` holds a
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
            if not KEY_CHUNK.match(user):
                raise BusConfigError(f"user must match {KEY_CHUNK.pattern}, got {user!r}")
        path = Path(directory).resolve()
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(path, 0o700)
        creds = cls(path, tuple(users))
        passwords = {u: secrets.token_urlsafe(24) for u in users}  # [A-Za-z0-9_-]: no ':'
        write_private(creds.dictionary_file,
                       "".join(f"{u}:{p}\n" for u, p in passwords.items()))
        for user, password in passwords.items():
            write_private(creds.auth_file(user),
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
    group.add_argument("--control-link", metavar="DIR", default=None,
                       help="sim and controller only: the direct control link's private "
                            "directory (common.bus.control_link)")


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
