"""Vision error vs distance with the realism camera on and off (issue 13, item 1).

``python -m bench.camera_realism [--distances 0.3 0.5 0.8] [--views 4] [--seed 0]
[--offset-px PX] [--renderer egl|tiny] [--json PATH]``

Each view places the object by ``random_object_pose`` (6.3) and a free camera (not the
robot's: the arm is parked upright, out of view) at the given range from the markers'
centre, tilted up to 25 deg, with the markers' centre ``offset_px`` from the principal
point (random direction, so the lens distortion matters). One 1024^2 pinhole render per
view; the columns are the vision estimate (``MarkerPoseEstimator``) from

* ``ideal``: the render itself with the exact pinhole (today's sim);
* ``realism``: the render through :class:`services.sim.camera_sensor.CameraSensor` of
  the default profile (distortion, lighting of the episode, shot + read noise; the
  camera is static, so no blur) with the calibrated intrinsics and distortion of
  ``--seed`` (``CameraRealism.calibration_result``);
* ``no_undistort``: the same image, calibrated intrinsics, distortion ignored.

Translation error |t - t*| [mm] of H_c^o against the truth, median and max per range.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from models import grasp_object
from models.params import CAMERA, HAND, CameraIntrinsics
from models.realism import Realism
from services.sim.camera import Renderer, RendererUnavailableError
from services.sim.camera_sensor import CameraSensor, frame_rng
from services.sim.world import World
from services.vision.detector import MarkerPoseEstimator

MARKER_CENTRE = np.concatenate(list(grasp_object.marker_corners_object().values())).mean(axis=0)
PARKED_Q = np.zeros(7)  # [rad] the arm upright, away from the object region


def camera_view(transform_object_to_base: np.ndarray, distance: float, offset_px: np.ndarray,
                tilt: float, axis_angle: float, roll: float,
                intrinsics: CameraIntrinsics = CAMERA) -> np.ndarray:
    """H_0^c of a camera that sees the markers' centre at ``distance`` [m] along the ray
    of pixel (cx, cy) + ``offset_px``, its z axis tilted by ``tilt`` [rad] from -y_o."""
    K = intrinsics
    R_o_c = np.column_stack(([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]))
    axis = np.array([np.cos(axis_angle), 0.0, np.sin(axis_angle)])
    R_o_c = Rotation.from_rotvec(tilt * axis).as_matrix() @ R_o_c
    R_o_c = R_o_c @ Rotation.from_euler("z", roll).as_matrix()
    ray = np.array([offset_px[0] / K.fx, offset_px[1] / K.fy, 1.0])
    ray /= np.linalg.norm(ray)
    H_o_c = np.eye(4)
    H_o_c[:3, :3] = R_o_c
    H_o_c[:3, 3] = MARKER_CENTRE - distance * (R_o_c @ ray)
    return transform_object_to_base @ H_o_c


def views(world: World, renderer: Renderer, distance: float, n: int, seed: int,
          offset_px: float = 300.0):
    """Yield (pinhole render, truth H_c^o) of ``n`` views at ``distance`` [m]."""
    rng = np.random.default_rng([seed, int(round(distance * 1000))])
    for i in range(n):
        H_ob = grasp_object.random_object_pose(seed * 100 + i)
        world.reset(PARKED_Q, np.asarray(HAND.q_h0), H_ob)
        a = rng.uniform(0, 2 * np.pi)
        H_bc = camera_view(H_ob, distance, offset_px * np.array([np.cos(a), np.sin(a)]),
                           rng.uniform(0, np.deg2rad(25)), rng.uniform(0, 2 * np.pi),
                           rng.uniform(-np.pi, np.pi))
        yield renderer.render_bgr(H_bc, CAMERA), np.linalg.inv(H_bc) @ H_ob


def _error_mm(result, truth: np.ndarray) -> float:
    if not result.ok:
        return float("nan")
    return 1000 * float(np.linalg.norm(result.transform_object_to_camera[:3, 3] - truth[:3, 3]))


def errors(image: np.ndarray, truth: np.ndarray, realism: Realism, episode_seed: int,
           calibration_seed: int, estimator: MarkerPoseEstimator) -> dict[str, float]:
    """Translation errors [mm] of the three columns of the module docstring."""
    cam = realism.camera
    draw = realism.draw_episode(episode_seed).camera
    sensed = CameraSensor(cam).apply(image, CAMERA, lighting_gain=draw.lighting_gain,
                                     rng=frame_rng(episode_seed, 0))
    cal = cam.calibration_result(calibration_seed)
    fx, fy, cx, cy = cal.intrinsics(CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, CAMERA.width)
    K_cal = CameraIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=CAMERA.width,
                             height=CAMERA.height)
    return {
        "ideal": _error_mm(estimator.estimate(image, CAMERA), truth),
        "realism": _error_mm(estimator.estimate(sensed, K_cal, cal.distortion_coeffs), truth),
        "no_undistort": _error_mm(estimator.estimate(sensed, K_cal), truth),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--distances", type=float, nargs="+", default=[0.3, 0.5, 0.8])
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--offset-px", type=float, default=300.0,
                   help="markers' centre from the principal point [px]")
    p.add_argument("--renderer", choices=("egl", "tiny"), default="egl")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    world = World(renderer="tiny")
    try:
        renderer = Renderer(world.client, args.renderer)
    except RendererUnavailableError:
        renderer = Renderer(world.client, "tiny")
    estimator = MarkerPoseEstimator()
    realism = Realism.default()
    summary = {}
    try:
        for d in args.distances:
            rows = [errors(img, truth, realism, args.seed * 100 + i, args.seed, estimator)
                    for i, (img, truth) in enumerate(views(world, renderer, d, args.views,
                                                           args.seed, args.offset_px))]
            col = {k: np.array([r[k] for r in rows]) for k in rows[0]}
            summary[d] = {k: {"median_mm": float(np.nanmedian(v)), "max_mm": float(np.nanmax(v)),
                              "detected": int(np.sum(np.isfinite(v)))} for k, v in col.items()}
            print(f"{d:.2f} m  " + "  ".join(
                f"{k}: median {s['median_mm']:.2f} max {s['max_mm']:.2f} mm "
                f"({s['detected']}/{len(rows)})" for k, s in summary[d].items()))
    finally:
        renderer.close()
        world.close()
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
