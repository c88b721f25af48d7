"""The command line every service shares, parsed once.

``--run-id``, ``--listen``, ``--connect`` (the bus), ``--rrd-dir``, ``--recording-id``,
``--viewer`` (the run's Rerun recording), ``--sync`` / ``--sync-timeout`` (the
deterministic lockstep, :mod:`common.sync`), ``--fault`` (injected faults, grammar of
:mod:`common.faults`), ``--realism`` (the realism profile as JSON, :mod:`models.realism`;
default: the ideal world) and the deployment options (:func:`common.bus.add_deployment_arguments`).
Each service adds only its own flags to :func:`service_parser`'s parser.
"""

from __future__ import annotations

import argparse

from common.bus import BusConfig, add_deployment_arguments, deployment_options
from common.faults import add_fault_argument
from common.sync import SYNC_TIMEOUT, SyncConfig
from models.realism import Realism, RealismError

__all__ = ["bus_config", "parse_realism", "service_parser", "sync_config"]


def parse_realism(text: str) -> Realism:
    """``--realism JSON`` -> Realism (``Realism.to_json``)."""
    try:
        return Realism.from_json(text)
    except RealismError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def service_parser(description: str) -> argparse.ArgumentParser:
    """A parser with the shared service flags (module docstring)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--run-id", required=True, help="namespace of this run")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect")
    p.add_argument("--rrd-dir", default=None, help="directory of the run's .rrd files")
    p.add_argument("--recording-id", default="dyngrasp", help="the run's Rerun recording id")
    p.add_argument("--viewer", default=None, help="Rerun viewer gRPC address to stream to")
    p.add_argument("--realism", type=parse_realism, default=Realism.ideal(),
                   help="the realism profile as JSON (models.realism.Realism.to_json)")
    p.add_argument("--sync", action="store_true",
                   help="deterministic lockstep: tie this stage to sim time (issue 19, "
                        "common/sync.py)")
    p.add_argument("--sync-timeout", type=float, default=SYNC_TIMEOUT,
                   help="[s wall] longest wait of a sync gate before it goes on (counted)")
    add_fault_argument(p)
    add_deployment_arguments(p)
    return p


def sync_config(args: argparse.Namespace) -> SyncConfig:
    """The deterministic-lockstep settings of the parsed shared flags."""
    return SyncConfig(enabled=bool(getattr(args, "sync", False)),
                      timeout=float(getattr(args, "sync_timeout", SYNC_TIMEOUT)))


def bus_config(args: argparse.Namespace, service: str) -> BusConfig:
    """The bus of ``service`` from the parsed shared flags."""
    return BusConfig(run_id=args.run_id, source=service, listen=tuple(args.listen),
                     connect=tuple(args.connect), **deployment_options(args))
