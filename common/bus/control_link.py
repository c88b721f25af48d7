"""The control link: a direct, access-controlled Zenoh link from the controller to the sim.

In the secured deployment (:mod:`common.bus.security`) every message crosses the router
(launch.py's session, a Python process at normal priority): the 1 kHz joint state and the
torque answering it make two hops each. A robot's control path has none, so the sim and
the controller also share a link of their own (issue 15, item 2):

* the sim opens a second session (a peer that only listens, no gossip, no scouting) on a
  Unix socket in the run's private credentials directory (mode 0700: only this Unix user
  can reach it, which is the same trust as the credential files);
* the controller opens a session (a peer without gossip or scouting, so that it dials
  until the sim listens and again after a sim restart) that connects only there, as
  ``controller`` with the link's **own** password; the router's dictionary does not hold
  it, and the sim's dictionary holds only it, so neither end can pose as the other
  anywhere else;
* the sim's session enforces ``deploy/control_link.json5``: the controller may send
  torques and subscribe to joint states, nothing else; it gets joint states, nothing
  else. Since the sim accepts every link of that session, every link carries a user
  (Zenoh's usrpwd authentication is one-way, docs/deployment.md).

The joint state still goes to the router too (the estimator and the launcher take it
there), and the sim still takes torques from the router (faults injected by the launcher
arrive that way); the controller answers only on the link.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from common.bus.config import BusConfig
from common.bus.security import Credentials, write_private
from common.bus.session import Bus
from common.errors import BusConfigError

__all__ = ["LINK_ACCESS_CONTROL", "LINK_SERVICES", "ControlLink", "control_link_config",
           "open_control_link"]

#: the link's access rules (the sim's session enforces them)
LINK_ACCESS_CONTROL = Path(__file__).resolve().parents[2] / "deploy" / "control_link.json5"
#: the two ends: the sim listens, the controller connects
LINK_SERVICES = ("sim", "controller")
_USER = "controller"
#: a Unix socket's path must fit sockaddr_un.sun_path (108 bytes on Linux, with its NUL)
MAX_SOCKET_PATH = 107
#: [ms] the controller's first wait before it dials the sim's socket again
LINK_RETRY_MS = 100


@dataclass(frozen=True)
class ControlLink:
    """The files of one run's control link, in one private directory."""

    directory: Path

    @property
    def socket_path(self) -> Path:
        """The Unix socket the sim listens on."""
        return self.directory / "link.sock"

    @property
    def endpoint(self) -> str:
        """The Zenoh locator of :attr:`socket_path`."""
        return f"unixsock-stream/{self.socket_path}"

    @property
    def dictionary_file(self) -> Path:
        """``controller:<link password>``: the only user the sim's session accepts."""
        return self.directory / "dictionary.txt"

    @property
    def controller_file(self) -> Path:
        """The controller's link credentials ``{"user", "password"}``."""
        return self.directory / "controller.json"

    @classmethod
    def generate(cls, directory: str | os.PathLike[str]) -> ControlLink:
        """A fresh random link password in ``directory`` (made mode 0700)."""
        path = Path(directory).resolve()
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(path, 0o700)
        link = cls(path)
        password = secrets.token_urlsafe(24)
        write_private(link.dictionary_file, f"{_USER}:{password}\n")
        write_private(link.controller_file,
                       json.dumps({"user": _USER, "password": password}) + "\n")
        return link

    def bus_config(self, run_id: str, service: str) -> BusConfig:
        """The link session of ``service`` ('sim' listens, 'controller' connects)."""
        if len(str(self.socket_path)) > MAX_SOCKET_PATH:
            raise BusConfigError(f"the control link's socket path {self.socket_path} is "
                                 f"longer than {MAX_SOCKET_PATH} characters (a Unix "
                                 "socket's limit); set TMPDIR to a shorter directory")
        if service == "sim":
            return BusConfig(run_id=run_id, source="sim", listen=(self.endpoint,),
                             mode="peer", gossip=False,
                             dictionary_file=str(self.dictionary_file),
                             access_control_file=str(LINK_ACCESS_CONTROL))
        if service == "controller":
            # a peer, not a client: a client's session cannot open before the sim
            # listens; a peer dials until it does, and again after a sim restart
            return BusConfig(run_id=run_id, source="controller", connect=(self.endpoint,),
                             mode="peer", gossip=False, connect_retry_ms=LINK_RETRY_MS,
                             **Credentials.load(self.controller_file))
        raise BusConfigError(f"the control link joins {LINK_SERVICES}, not {service!r}")

    @classmethod
    def of_deployment(cls, credentials: Credentials) -> ControlLink:
        """The link of a secured run: a sub-directory of its private credentials
        directory, generated on first use (so that every caller of one run agrees)."""
        directory = credentials.directory / "control_link"
        link = cls(directory)
        return link if link.controller_file.is_file() else cls.generate(directory)

    def cli_args(self) -> tuple[str, ...]:
        """The ``--control-link`` option of either end."""
        return ("--control-link", str(self.directory))


def _link_of(args: argparse.Namespace) -> ControlLink | None:
    """The link of ``--control-link DIR``, None without."""
    directory = getattr(args, "control_link", None)
    if directory is None:
        return None
    if not Path(directory).is_dir():
        raise BusConfigError(f"--control-link {directory!r} is not a directory")
    return ControlLink(Path(directory))


def control_link_config(args: argparse.Namespace, service: str) -> BusConfig | None:
    """The link session of ``service`` from its ``--control-link DIR``, None without."""
    link = _link_of(args)
    return None if link is None else link.bus_config(args.run_id, service)


def open_control_link(args: argparse.Namespace, service: str,
                      cleanups: list[Callable[[], None]]) -> Bus | None:
    """The open link session of ``service`` (closed by ``cleanups``), None without
    ``--control-link``."""
    link = _link_of(args)
    if link is None:
        return None
    config = link.bus_config(args.run_id, service)
    if service == "sim":  # a socket left by an earlier sim of this run (a restart)
        link.socket_path.unlink(missing_ok=True)
    bus = Bus(config)
    cleanups.append(bus.close)
    return bus
