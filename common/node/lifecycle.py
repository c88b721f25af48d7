"""The life of a service process: parse, log, open the bus, build the node, serve, stop.

:func:`run_service` is every service's ``main``: it parses the shared flags
(:mod:`common.node.cli`) and the service's own, sets up logging, turns SIGINT/SIGTERM
into :meth:`ServiceNode.stop`, opens the bus, makes the recorder, has the service build
its node from a :class:`ServiceContext`, runs it until stopped, then closes the node,
the bus, the recorder and whatever the service registered in ``cleanups``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from common.bus import Bus, BusLike
from common.faults import Fault, for_service
from common.node.cli import bus_config
from common.recording import Recorder

__all__ = ["ServiceContext", "ServiceNode", "WaitingNode", "run_service"]

log = logging.getLogger(__name__)


class ServiceNode(Protocol):
    """A service's node as :func:`run_service` drives it."""

    def run(self) -> None:
        """Serve until :meth:`stop`."""
        ...

    def stop(self) -> None:
        """Ask :meth:`run` to return (called from a signal handler: quick, idempotent)."""
        ...

    def close(self) -> None:
        """Release threads and endpoints; send the last heartbeat."""
        ...


class WaitingNode:
    """``run``/``stop`` of a node whose work happens in callbacks and threads."""

    def __init__(self) -> None:
        self._serving = threading.Event()

    def run(self) -> None:
        """Block until :meth:`stop`."""
        self._serving.wait()

    def stop(self) -> None:
        """Let :meth:`run` return."""
        self._serving.set()


@dataclass
class ServiceContext:
    """What a service needs to build its node."""

    service: str
    args: argparse.Namespace  # shared and own flags
    bus: BusLike
    recorder: Recorder  # disabled without --rrd-dir
    faults: list[Fault]  # the --fault specs this service carries out
    cleanups: list[Callable[[], None]] = field(default_factory=list)  # after the bus closed


def run_service(service: str, parser: argparse.ArgumentParser,
                build: Callable[[ServiceContext], ServiceNode],
                argv: list[str] | None = None) -> int:
    """Run ``service`` until SIGINT/SIGTERM (module docstring); returns the exit code."""
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO,
                        format=f"%(asctime)s {service} %(levelname)s %(message)s")
    nodes: list[ServiceNode] = []
    stopping = threading.Event()

    def on_signal(*_: object) -> None:
        stopping.set()
        for node in nodes:
            node.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    recorder = Recorder(service, args.rrd_dir, args.recording_id, args.viewer)
    cleanups: list[Callable[[], None]] = []
    try:
        with Bus(bus_config(args, service)) as bus:
            ctx = ServiceContext(service, args, bus, recorder,
                                 for_service(args.fault, service), cleanups)
            node = build(ctx)
            nodes.append(node)
            if stopping.is_set():  # signalled while the node was being built
                node.stop()
            node.run()
            node.close()
    finally:
        recorder.close()
        for cleanup in reversed(cleanups):
            cleanup()
    return 0
