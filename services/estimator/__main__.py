"""``python -m services.estimator --run-id ID --connect tcp/127.0.0.1:7447``: the EKF service."""

from __future__ import annotations

import argparse
import math
import sys

from common.node import ServiceContext, run_service, service_parser, sync_config
from models.params import KALMAN
from services.estimator.ekf import THESIS_FILTER_DT, FilterConfig, ObjectPoseFilter
from services.estimator.ekf.config import MOVING_Q_DIAG
from services.estimator.node import EstimatorNode, NodeConfig


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


def filter_config(args: argparse.Namespace) -> FilterConfig:
    """The filter's settings of the parsed command line (also bench.turn_model's)."""
    q_diag = args.q_diag
    if q_diag is None:  # Table A.5, or the constant-velocity model's small pose walk
        q_diag = MOVING_Q_DIAG if args.motion_model != "still" else KALMAN.q_diag
    return FilterConfig(r_diag=args.r_diag, q_diag=q_diag, max_age=args.max_age,
                        gate_probability=args.gate, gate_translation=args.gate_translation,
                        gate_rotation=math.radians(args.gate_rotation),
                        min_confirmations=args.confirmations, nominal_dt=args.q_step,
                        r_model=args.r_model, pixel_noise=args.pixel_noise,
                        focal_px=args.focal_px, marker_baseline=args.marker_baseline,
                        motion_model=args.motion_model,
                        q_linear_acceleration=args.q_linear_acceleration,
                        q_angular_acceleration=args.q_angular_acceleration,
                        q_turn_acceleration=args.q_turn_acceleration,
                        planar=args.planar_motion)


def build(ctx: ServiceContext) -> EstimatorNode:
    """The estimator node of the parsed command line."""
    args = ctx.args
    config = filter_config(args)
    return EstimatorNode(ctx.bus, ObjectPoseFilter(config), NodeConfig(publish_rate=args.rate,
                                                                    sync=sync_config(args)),
                         ctx.recorder)


def parser() -> argparse.ArgumentParser:
    """The service's command line (the shared flags and its own)."""
    defaults = FilterConfig()
    p = service_parser("dyngrasp object pose estimator (EKF, Sec. 3.2)")
    p.add_argument("--rate", type=float, default=100.0, help="publish rate [Hz sim time]")
    p.add_argument("--max-age", type=float, default=defaults.max_age,
                   help="estimate invalid when the last measurement is older [s]")
    p.add_argument("--r-diag", type=_floats, default=defaults.r_diag,
                   help="R_k, 7 (quat, d) or 6 (rotvec [rad^2], d [m^2]) comma-separated")
    p.add_argument("--q-diag", type=_floats, default=None,
                   help="Q_k per step of --q-step: w_omega (3) [(rad/s)^2], w_v (3) [(m/s)^2] "
                        "(default: Table A.5; with --motion-model constant_velocity "
                        f"{MOVING_Q_DIAG[0]:g} each)")
    p.add_argument("--q-step", type=float, default=defaults.nominal_dt,
                   help="[s] the step at which --q-diag is the per-step covariance "
                        f"(default {defaults.nominal_dt:g}; {THESIS_FILTER_DT:g}: Table A.5 "
                        "at the thesis' 125 us filter task, i.e. 1/8 of the noise)")
    p.add_argument("--r-model", choices=("constant", "distance"), default=defaults.r_model,
                   help="R_k: constant (--r-diag) or growing with the distance (pinhole "
                        "model: --pixel-noise, --focal-px, --marker-baseline)")
    p.add_argument("--pixel-noise", type=float, default=defaults.pixel_noise,
                   help="[px] image corner noise of --r-model distance")
    p.add_argument("--focal-px", type=float, default=defaults.focal_px,
                   help="[px] focal length of --r-model distance (scale it with "
                        "--camera-scale)")
    p.add_argument("--marker-baseline", type=float, default=defaults.marker_baseline,
                   help="[m] extent of the marker pattern of --r-model distance")
    p.add_argument("--motion-model", choices=("still", "constant_velocity", "constant_turn"),
                   default=defaults.motion_model,
                   help="process model: still (the thesis), constant_velocity (the "
                        "object's twist in the state, published with the pose; issue 17) "
                        "or constant_turn (and the turn rate of its velocity about z)")
    p.add_argument("--q-linear-acceleration", type=float,
                   default=defaults.q_linear_acceleration,
                   help="constant_velocity: white acceleration noise of the object's "
                        "velocity per step of --q-step [(m/s^2)^2]")
    p.add_argument("--q-angular-acceleration", type=float,
                   default=defaults.q_angular_acceleration,
                   help="constant_velocity: the same for its angular velocity [(rad/s^2)^2]")
    p.add_argument("--q-turn-acceleration", type=float,
                   default=defaults.q_turn_acceleration,
                   help="constant_turn: the same for the turn rate [(rad/s^2)^2]")
    p.add_argument("--planar-motion", action="store_true",
                   help="constant_velocity: the object moves in the base's x-y plane and "
                        "turns about z only (a conveyor, a turntable): v_z, w_x, w_y stay 0")
    p.add_argument("--gate", type=float, default=defaults.gate_probability,
                   help="chi-square gate probability (1: no gating at all)")
    p.add_argument("--gate-translation", type=float, default=defaults.gate_translation,
                   help="distance gate: largest accepted position innovation [m] (inf: off)")
    p.add_argument("--gate-rotation", type=float,
                   default=math.degrees(defaults.gate_rotation),
                   help="distance gate: largest accepted rotation innovation [deg] (inf: off)")
    p.add_argument("--confirmations", type=int, default=3,
                   help="accepted measurements since (re-)initialisation before the "
                        "estimate is valid (1: as the thesis)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, open the bus, run until SIGINT/SIGTERM."""
    return run_service("estimator", parser(), build, argv)


if __name__ == "__main__":
    sys.exit(main())
