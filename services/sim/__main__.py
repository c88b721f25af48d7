"""``python -m services.sim``: run the simulation service."""

from __future__ import annotations

import argparse
import sys

from common.bus import open_control_link
from common.node import ServiceContext, run_service, service_parser, sync_config
from models.motion import MotionError, parse_motion
from services.sim.core import SimConfig, SimCore
from services.sim.node import NodeConfig, SimNode


def render_worker_on(choice: str, mode: str) -> bool:
    """Whether the frames come from the render worker: ``auto`` uses it in realtime,
    where a frame rendered in the loop stalls the 1 kHz step for its whole render, and
    not in lockstep, where on 2 cores it measured 8 % slower (docs/benchmarks.md)."""
    return choice == "on" or (choice == "auto" and mode == "realtime")


def build(ctx: ServiceContext) -> SimNode:
    """The sim node of the parsed command line (the core is closed after the bus)."""
    args = ctx.args
    core = SimCore(SimConfig(watchdog_timeout=args.watchdog,
                             flexible_joints=args.flexible_joints,
                             camera_scale=args.camera_scale, renderer=args.renderer,
                             realism=args.realism, motion=args.motion))
    ctx.cleanups.append(core.close)
    config = NodeConfig(mode=args.mode, lockstep_deadline=args.deadline,
                        camera_rate=args.camera_rate, max_steps=args.max_steps,
                        render_worker=render_worker_on(args.render_worker, args.mode),
                        sync=args.sync and args.mode == "lockstep",
                        sync_timeout=sync_config(args).timeout,
                        bus_state_rate=args.bus_state_rate)
    # the direct sim <-> controller link (common.bus.control_link), None without
    link = open_control_link(args, "sim", ctx.cleanups)
    return SimNode(ctx.bus, core, config, ctx.recorder, faults=ctx.faults, link=link)


def motion_spec(spec: str) -> str:
    """``--motion``'s value, checked at start-up (``models.motion.parse_motion``)."""
    try:
        parse_motion(spec)
    except MotionError as exc:
        raise argparse.ArgumentTypeError(f"MotionError: {exc}") from exc
    return spec


def parser() -> argparse.ArgumentParser:
    """The service's command line (the shared flags and its own)."""
    p = service_parser("dyngrasp simulation service (PyBullet)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--deadline", type=float, default=0.05, help="lockstep deadline [s wall]")
    p.add_argument("--camera-rate", type=float, default=10.0, help="[Hz sim time], 0: off")
    p.add_argument("--camera-scale", type=float, default=1.0, help="image size / 1024")
    p.add_argument("--flexible-joints", action="store_true",
                   help="motor-side dynamics (also on with robot.flexible_joints)")
    p.add_argument("--renderer", choices=("egl", "tiny"), default="egl")
    p.add_argument("--render-worker", choices=("auto", "on", "off"), default="auto",
                   help="frames from a render process beside the physics (EGL); auto: on "
                        "in realtime, off in lockstep (measured faster on 2 cores)")
    p.add_argument("--watchdog", type=float, default=0.05, help="torque timeout [s sim]")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--bus-state-rate", type=float, default=1000.0,
                   help="[Hz sim] the joint state on the bus when --control-link carries "
                        "the controller's (the estimator's and the launcher's copy)")
    p.add_argument("--motion", type=motion_spec, default="still",
                   help="the support's motion (issue 17): still, linear:V[:HEADING_DEG], "
                        "vary:V0-V1, circular:V, sinusoid:V, turntable:V [m/s]; with a "
                        "moving task the reset pose is where the object meets the grasp")
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, run the sim until SIGINT/SIGTERM."""
    return run_service("sim", parser(), build, argv)


if __name__ == "__main__":
    sys.exit(main())
