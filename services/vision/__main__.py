"""``python -m services.vision``: run the vision service (ArUco markers -> object pose)."""

from __future__ import annotations

import argparse
import sys

from common.node import ServiceContext, run_service, service_parser, sync_config
from services.vision.detector import DetectorConfig, MarkerPoseEstimator
from services.vision.node import NodeConfig, VisionNode


def build(ctx: ServiceContext) -> VisionNode:
    """The vision node of the parsed command line."""
    args = ctx.args
    estimator = MarkerPoseEstimator(config=DetectorConfig(max_rms_px=args.max_rms))
    calibration = args.realism.camera.calibration_result(args.calibration_seed)
    config = NodeConfig(status_period=args.status_period, fault_seed=args.fault_seed,
                        record_every=args.record_every,
                        calibration=None if calibration.exact else calibration,
                        sync=sync_config(ctx.args).enabled)
    return VisionNode(ctx.bus, estimator, config, ctx.recorder, faults=ctx.faults)


def parser() -> argparse.ArgumentParser:
    """The service's command line (the shared flags and its own)."""
    p = service_parser("dyngrasp vision service (ArUco + PnP)")
    p.add_argument("--status-period", type=float, default=1.0, help="heartbeat period [s]")
    p.add_argument("--max-rms", type=float, default=DetectorConfig.max_rms_px,
                   help="worst accepted RMS reprojection error [px]")
    p.add_argument("--record-every", type=int, default=1,
                   help="log every n-th processed image into the recording")
    p.add_argument("--fault-seed", type=int, default=0, help="seed of injected false detections")
    p.add_argument("--calibration-seed", type=int, default=0,
                   help="seed of the camera calibration error (realism camera.calibration)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, run until SIGINT/SIGTERM."""
    return run_service("vision", parser(), build, argv)


if __name__ == "__main__":
    sys.exit(main())
