"""``python -m services.vision``: run the vision service (ArUco markers -> object pose)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from common.bus import Bus, BusConfig, add_deployment_arguments, deployment_options
from common.faults import add_fault_argument, for_service
from common.recording import Recorder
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
    p.add_argument("--rrd-dir", default=None, help="write the Rerun recording here")
    p.add_argument("--recording-id", default="dyngrasp")
    p.add_argument("--viewer", default=None, help="Rerun viewer gRPC address to stream to")
    p.add_argument("--record-every", type=int, default=1,
                   help="log every n-th processed image into the recording")
    p.add_argument("--fault-seed", type=int, default=0, help="seed of injected false detections")
    add_fault_argument(p)
    add_deployment_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s vision %(levelname)s %(message)s")
    bus_config = BusConfig(run_id=args.run_id, source="vision", listen=tuple(args.listen),
                           connect=tuple(args.connect), **deployment_options(args))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    estimator = MarkerPoseEstimator(config=DetectorConfig(max_rms_px=args.max_rms))
    with Bus(bus_config) as bus:
        recorder = Recorder("vision", args.rrd_dir, args.recording_id, args.viewer)
        config = NodeConfig(status_period=args.status_period, fault_seed=args.fault_seed,
                            record_every=args.record_every)
        node = VisionNode(bus, estimator, config, recorder,
                          faults=for_service(args.fault, "vision"))
        stop.wait()
        node.close()
        recorder.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
