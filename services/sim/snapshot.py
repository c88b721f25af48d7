"""One camera frame with its ground truth, for vision work without the full simulation.

``python -m services.sim.snapshot --q0 a|b --seed N --out DIR [--scale S]
[--renderer tiny|egl]`` builds a :class:`services.sim.world.World`, puts the arm at the
start pose (6.1a) (``a``) or (6.1b) (``b``) with the fingers at ``HAND.q_h0`` and the
object at ``random_object_pose(N)`` (6.3), and writes

* ``DIR/image.png``: the eye-in-hand image (BGR PNG, ``cv2.imwrite``);
* ``DIR/truth.json``: the intrinsics (3.4) of that image, the ArUco dictionary, the
  marker corners in the object frame (OpenCV corner order), and the transforms
  ``transform_object_to_camera`` (H_c^o, OpenCV camera axes, (3.3)),
  ``transform_camera_to_base`` (H_0^c) and ``transform_object_to_base`` (H_0^o), 4x4
  lists of lists with H_c^o = (H_0^c)^-1 H_0^o.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from models import grasp_object as obj
from models.params import CAMERA, HAND, SCENARIO, CameraIntrinsics
from services.sim.camera import BACKENDS
from services.sim.world import World

START_POSES = {"a": SCENARIO.q0_a, "b": SCENARIO.q0_b}


def truth_document(intrinsics: CameraIntrinsics, transform_camera_to_base: np.ndarray,
                   transform_object_to_base: np.ndarray) -> dict[str, Any]:
    """The ``truth.json`` content for one frame (SI units, pixels for intrinsics)."""
    H_oc = np.linalg.inv(transform_camera_to_base) @ transform_object_to_base
    return {
        "intrinsics": {"fx": intrinsics.fx, "fy": intrinsics.fy, "cx": intrinsics.cx,
                       "cy": intrinsics.cy, "width": intrinsics.width,
                       "height": intrinsics.height},
        "aruco_dictionary": obj.ARUCO_DICTIONARY,
        "marker_size": obj.MARKER_SIZE,
        "markers": {str(mid): corners.tolist()
                    for mid, corners in sorted(obj.marker_corners_object().items())},
        "transform_object_to_camera": H_oc.tolist(),
        "transform_camera_to_base": np.asarray(transform_camera_to_base).tolist(),
        "transform_object_to_base": np.asarray(transform_object_to_base).tolist(),
    }


def snapshot(q0: str, seed: int, out: Path, scale: float = 1.0,
             renderer: str = "egl") -> tuple[Path, Path]:
    """Render one frame from start pose ``q0`` ("a" or "b") and write image + truth."""
    intrinsics = CAMERA.scaled(scale) if scale != 1.0 else CAMERA
    world = World(renderer=renderer)  # type: ignore[arg-type]
    try:
        world.reset(np.asarray(START_POSES[q0]), np.asarray(HAND.q_h0),
                    obj.random_object_pose(seed))
        H_cb = world.transform_camera_to_base()
        H_ob = world.transform_object_to_base()
        image = world.render(intrinsics)
    finally:
        world.close()
    out.mkdir(parents=True, exist_ok=True)
    image_path, truth_path = out / "image.png", out / "truth.json"
    if not cv2.imwrite(str(image_path), image):
        raise OSError(f"could not write {image_path}")
    truth = truth_document(intrinsics, H_cb, H_ob)
    truth.update({"start_pose": q0, "seed": seed, "renderer": renderer})
    truth_path.write_text(json.dumps(truth, indent=2) + "\n")
    return image_path, truth_path


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m services.sim.snapshot",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--q0", choices=sorted(START_POSES), required=True,
                        help="start pose (6.1a) or (6.1b)")
    parser.add_argument("--seed", type=int, required=True, help="object pose seed (6.3)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="image scale, intrinsics CAMERA.scaled(S) (default 1)")
    parser.add_argument("--renderer", choices=BACKENDS, default="egl")
    args = parser.parse_args(argv)
    if args.scale <= 0:
        parser.error("--scale must be positive")
    image, truth = snapshot(args.q0, args.seed, args.out, args.scale, args.renderer)
    print(f"wrote {image} and {truth}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
