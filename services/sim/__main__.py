"""``python -m services.sim``: run the simulation service."""

from __future__ import annotations

import argparse
import logging
import signal
import sys

from common.bus import Bus, BusConfig, add_deployment_arguments, deployment_options
from common.faults import add_fault_argument, for_service
from common.recording import Recorder
from services.sim.core import SimConfig, SimCore
from services.sim.node import NodeConfig, SimNode


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, run the sim until SIGINT/SIGTERM."""
    p = argparse.ArgumentParser(description="dyngrasp simulation service (PyBullet)")
    p.add_argument("--run-id", required=True, help="namespace of this run")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--deadline", type=float, default=0.05, help="lockstep deadline [s wall]")
    p.add_argument("--camera-rate", type=float, default=10.0, help="[Hz sim time], 0: off")
    p.add_argument("--camera-scale", type=float, default=1.0, help="image size / 1024")
    p.add_argument("--flexible-joints", action="store_true", help="motor-side dynamics")
    p.add_argument("--renderer", choices=("egl", "tiny"), default="egl")
    p.add_argument("--watchdog", type=float, default=0.05, help="torque timeout [s sim]")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--rrd-dir", default=None, help="write the Rerun recording here")
    p.add_argument("--recording-id", default="dyngrasp")
    p.add_argument("--viewer", default=None, help="Rerun viewer gRPC address to stream to")
    add_fault_argument(p)
    add_deployment_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s sim %(levelname)s %(message)s")
    bus_config = BusConfig(run_id=args.run_id, source="sim", listen=tuple(args.listen),
                           connect=tuple(args.connect), **deployment_options(args))
    core = SimCore(SimConfig(watchdog_timeout=args.watchdog,
                             flexible_joints=args.flexible_joints,
                             camera_scale=args.camera_scale, renderer=args.renderer))
    with Bus(bus_config) as bus:
        recorder = Recorder("sim", args.rrd_dir, args.recording_id, args.viewer)
        node = SimNode(bus, core, NodeConfig(mode=args.mode, lockstep_deadline=args.deadline,
                                             camera_rate=args.camera_rate), recorder,
                       faults=for_service(args.fault, "sim"))
        signal.signal(signal.SIGTERM, lambda *_: node.stop())
        signal.signal(signal.SIGINT, lambda *_: node.stop())
        node.run(args.max_steps)
        recorder.close()
    core.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
