"""``python -m services.controller``: run the controller service."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from common.bus import Bus, BusConfig, add_deployment_arguments, deployment_options
from common.recording import Recorder
from services.controller.core import ControllerCore
from services.controller.node import ControllerNode


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, serve until SIGINT/SIGTERM."""
    p = argparse.ArgumentParser(description="dyngrasp controller service")
    p.add_argument("--run-id", required=True)
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--flexible-joints", action="store_true")
    p.add_argument("--rrd-dir", default=None, help="directory of the run's .rrd files")
    p.add_argument("--recording-id", default=None, help="the run's Rerun recording id")
    p.add_argument("--viewer", default=None, help="Rerun viewer gRPC address to stream to")
    add_deployment_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s controller %(message)s")
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    config = BusConfig(run_id=args.run_id, source="controller", listen=tuple(args.listen),
                       connect=tuple(args.connect), **deployment_options(args))
    recorder = (Recorder("controller", args.rrd_dir, args.recording_id or "dyngrasp",
                         args.viewer) if args.rrd_dir is not None else None)
    with Bus(config) as bus:
        node = ControllerNode(bus, ControllerCore(flexible_joints=args.flexible_joints),
                              recorder=recorder)
        done.wait()
        node.stop()
    if recorder is not None:
        recorder.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
