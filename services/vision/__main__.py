"""``python -m services.vision``: run the vision service (ArUco markers -> object pose)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from common.bus import Bus, BusConfig
from services.vision.detector import DetectorConfig, MarkerPoseEstimator
from services.vision.node import NodeConfig, VisionNode


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, run until SIGINT/SIGTERM."""
    p = argparse.ArgumentParser(description="dyngrasp vision service (ArUco + PnP)")
    p.add_argument("--run-id", required=True, help="namespace of this run")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect")
    p.add_argument("--status-period", type=float, default=1.0, help="heartbeat period [s]")
    p.add_argument("--max-rms", type=float, default=DetectorConfig.max_rms_px,
                   help="worst accepted RMS reprojection error [px]")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s vision %(levelname)s %(message)s")
    bus_config = BusConfig(run_id=args.run_id, source="vision", listen=tuple(args.listen),
                           connect=tuple(args.connect))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    estimator = MarkerPoseEstimator(config=DetectorConfig(max_rms_px=args.max_rms))
    with Bus(bus_config) as bus:
        node = VisionNode(bus, estimator, NodeConfig(status_period=args.status_period))
        stop.wait()
        node.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
