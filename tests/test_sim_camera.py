"""Rendered marker images agree with the pinhole model (3.1)-(3.5); snapshot CLI.

Corner accuracy is checked on every detected marker that is *fully visible*: its quiet
zone lies inside the image and no robot link (tiny segmentation mask) and no part of
the object itself (ray tests against the object's boxes; the flange hides wing markers
in oblique views) covers it. A partly covered marker that is still detected has a
wrong corner where the dark fingertip merges with its black border; that is the
detector's business, not the renderer's, and is only counted here.

The detector uses ``CORNER_REFINE_SUBPIX`` with a refinement window relative to the
module size of 1.0 (OpenCV default 0.3) and a stop accuracy of 0.01 px (default 0.1):
with the defaults the sub-pixel step alone scatters ~0.5 px on 30 px markers.

Measured (20 seeds x 2 start poses, 86 fully visible markers, 344 corners):
EGL 1024^2 max 0.35 px, EGL 512^2 max 0.92 px (in 512^2 pixels), TinyRenderer
1024^2 max 1.16 px, 512^2 max 1.57 px. The TinyRenderer samples textures without
filtering; the hard, aliased marker edges give the sub-pixel refinement ~0.35 px (1
sigma) of scatter, so it gets a tolerance of 1.5 px and a bias bound instead of 1 px.
"""

from __future__ import annotations

import json
import subprocess
import sys
from functools import cache

import cv2
import numpy as np
import pybullet as pb
import pytest

from models import grasp_object as obj
from models.camera import opengl_projection_matrix, project_points, pybullet_view_matrix
from models.params import CAMERA, HAND, SCENARIO, CameraIntrinsics
from services.sim import snapshot
from services.sim.camera import (
    CAMERA_FAR,
    CAMERA_NEAR,
    Renderer,
    render_bgr,
)
from services.sim.object_assets import aruco_dictionary
from services.sim.world import World

START = {"a": SCENARIO.q0_a, "b": SCENARIO.q0_b}
MARKERS = obj.marker_corners_object()
MARKER_IDS = set(MARKERS)
ALL_CORNERS = np.vstack([MARKERS[m] for m in sorted(MARKERS)])  # (12, 3)
RATE_SEEDS = range(100)
# measured with RATE_SEEDS and the default (tiny) renderer: fraction of (6.3) poses whose 12
# marker corners all project into the image from (6.1b), and the detection rate there
FOV_FRACTION_B = 0.74
RATE_IN_FOV_B = 0.743


@pytest.fixture(scope="module")
def world():
    w = World(renderer="tiny")  # EGL is the sim's default; these tests pin the tiny backend
    yield w
    w.close()


@pytest.fixture(scope="module")
def egl(world):
    # No skip: a machine without EGL must fail here (apt: libegl1 libgl1-mesa-dri
    # libegl-mesa0), otherwise the accuracy of the fast backend goes unchecked.
    r = Renderer(world.client, "egl")
    yield r
    r.close()


@cache
def detector() -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.relativeCornerRefinmentWinSize = 1.0
    params.cornerRefinementMinAccuracy = 0.01
    params.cornerRefinementMaxIterations = 100
    return cv2.aruco.ArucoDetector(aruco_dictionary(), params)


def detect(image: np.ndarray) -> dict[int, np.ndarray]:
    corners, ids, _ = detector().detectMarkers(image)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel(), strict=True)}


def place(world: World, q0: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Reset to start pose q0 with the object at (6.3) pose ``seed``: (H_0^c, H_c^o)."""
    world.reset(np.asarray(START[q0]), np.asarray(HAND.q_h0), obj.random_object_pose(seed))
    H_cb = world.transform_camera_to_base()
    return H_cb, np.linalg.inv(H_cb) @ world.transform_object_to_base()


def fully_visible(world: World, H_cb: np.ndarray, H_oc: np.ndarray) -> dict[int, bool]:
    """Marker id -> quiet zone inside the image and covered neither by robot nor object."""
    K = CAMERA.scaled(0.25)
    _, _, _, _, seg = pb.getCameraImage(
        K.width, K.height, viewMatrix=pybullet_view_matrix(H_cb),
        projectionMatrix=opengl_projection_matrix(K, CAMERA_NEAR, CAMERA_FAR),
        renderer=pb.ER_TINY_RENDERER, physicsClientId=world.client)
    body = np.asarray(seg).reshape(K.height, K.width) & 0xFFFFFF
    H_ob = H_cb @ H_oc
    half = obj.MARKER_SIZE / 2 + obj.MARKER_MARGIN
    grid = np.linspace(-1.0, 1.0, 9)
    out = {}
    for mid, corners in MARKERS.items():
        centre = corners.mean(axis=0)
        quiet = centre + (corners - centre) * (half / (obj.MARKER_SIZE / 2))
        q = project_points(quiet, H_oc, K)
        if np.isnan(q).any() or not np.all((q >= 2) & (q <= [K.width - 3, K.height - 3])):
            out[mid] = False
            continue
        mask = np.zeros(body.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.round(q * 16).astype(np.int32), 1, shift=4)
        mask = cv2.dilate(mask, np.ones((5, 5), np.uint8))  # +-8 px at full resolution
        robot_free = not np.any(body[mask > 0] == world.robot)
        # rays from the camera to points 0.5 mm above the quiet zone (+1 mm) hit nothing
        s = half + 0.001
        pts = np.array([[centre[0] + a * s, centre[1] + 5e-4, centre[2] + b * s]
                        for a in grid for b in grid])
        pts_b = pts @ H_ob[:3, :3].T + H_ob[:3, 3]
        hits = pb.rayTestBatch([list(H_cb[:3, 3])] * len(pts_b), pts_b.tolist(),
                               physicsClientId=world.client)
        out[mid] = robot_free and all(h[0] == -1 for h in hits)
    return out


def corner_errors(world: World, renderer: Renderer, K: CameraIntrinsics,
                  cases: list[tuple[str, int]]) -> tuple[np.ndarray, int, int]:
    """Detected minus projected corners (N, 4, 2) of fully visible markers, + counts."""
    errors, occluded, frames_without = [], 0, 0
    for q0, seed in cases:
        H_cb, H_oc = place(world, q0, seed)
        found = detect(renderer.render_bgr(H_cb, K))
        assert set(found) <= MARKER_IDS, (q0, seed, sorted(found))
        visible = fully_visible(world, H_cb, H_oc)
        checked = 0
        for mid, detected in found.items():
            if not visible[mid]:
                occluded += 1
                continue
            truth = project_points(MARKERS[mid], H_oc, K)
            # the corner ORDER matches: no cyclic shift of the detected corners fits better
            shifts = [np.abs(np.roll(detected, k, axis=0) - truth).max() for k in range(4)]
            assert int(np.argmin(shifts)) == 0, (q0, seed, mid, shifts)
            errors.append(detected - truth)
            checked += 1
        frames_without += checked == 0
    return np.array(errors), occluded, frames_without


CASES = [(q0, seed) for q0 in ("a", "b") for seed in range(4)]


def _assert_accuracy(errors: np.ndarray, occluded: int, frames_without: int,
                     tol: float, n_cases: int = len(CASES)) -> None:
    norms = np.linalg.norm(errors, axis=-1)
    assert len(errors) >= 2 * n_cases, f"only {len(errors)} markers checked"
    assert frames_without == 0
    assert occluded <= n_cases // 2
    assert norms.max() <= tol, f"max corner error {norms.max():.3f} px > {tol} px"
    assert np.all(np.abs(errors.reshape(-1, 2).mean(axis=0)) < 0.15)  # no bias


def test_egl_corners_within_one_pixel(world, egl):
    _assert_accuracy(*corner_errors(world, egl, CAMERA, CASES), tol=1.0)


def test_egl_scaled_intrinsics_corners_within_one_pixel(world, egl):
    K = CAMERA.scaled(0.5)
    _assert_accuracy(*corner_errors(world, egl, K, CASES), tol=1.0)


def test_tiny_corners_agree_with_projection(world):
    tiny = Renderer(world.client)
    _assert_accuracy(*corner_errors(world, tiny, CAMERA, CASES), tol=1.5)


def test_tiny_scaled_intrinsics_corners_agree(world):
    tiny = Renderer(world.client)
    K = CAMERA.scaled(0.5)
    _assert_accuracy(*corner_errors(world, tiny, K, CASES[::2]), tol=2.0, n_cases=4)


def test_renderer_api(world):
    H_cb, _ = place(world, "a", 0)
    K = CAMERA.scaled(0.25)
    img = Renderer(world.client).render_bgr(H_cb, K)
    assert img.shape == (K.height, K.width, 3) and img.dtype == np.uint8
    assert np.array_equal(img, render_bgr(world.client, H_cb, K))
    assert np.array_equal(img, world.render(K))
    with pytest.raises(ValueError):
        Renderer(world.client, "vulkan")  # type: ignore[arg-type]


def test_egl_mirror_follows_the_scene(world, egl):
    K = CAMERA.scaled(0.25)
    H_cb, _ = place(world, "a", 1)
    first = egl.render_bgr(H_cb, K)
    place(world, "a", 2)
    second = egl.render_bgr(H_cb, K)
    assert first.shape == (K.height, K.width, 3)
    assert np.mean(np.any(first != second, axis=2)) > 0.01  # the object moved
    # the fingertips (in front of the depth split) are drawn where the tiny renderer's
    # segmentation sees the robot, i.e. not the EGL clear colour (0.7, 0.7, 0.8)
    _, _, _, _, seg = pb.getCameraImage(
        K.width, K.height, viewMatrix=pybullet_view_matrix(H_cb),
        projectionMatrix=opengl_projection_matrix(K, CAMERA_NEAR, CAMERA_FAR),
        renderer=pb.ER_TINY_RENDERER, physicsClientId=world.client)
    robot = (np.asarray(seg).reshape(K.height, K.width) & 0xFFFFFF) == world.robot
    assert robot.mean() > 0.05
    clear = np.all(np.abs(second.astype(int) - [204, 178, 178]) <= 2, axis=2)
    assert np.mean(clear[robot]) < 0.01


# --------------------------------------------------------------------- detection rate
def _all_corners_in_image(H_oc: np.ndarray, K: CameraIntrinsics = CAMERA) -> bool:
    uv = project_points(ALL_CORNERS, H_oc, K)
    return bool(np.all((uv >= -0.5) & (uv <= [K.width - 0.5, K.height - 0.5])))


@cache
def _rates(q0: str) -> tuple[float, float]:
    """(fraction of poses with all 12 corners in the image, >= 2 markers rate there)."""
    w = World()
    try:
        in_fov, hits = 0, 0
        for seed in RATE_SEEDS:
            H_cb, H_oc = place(w, q0, seed)
            if not _all_corners_in_image(H_oc):
                continue
            in_fov += 1
            found = detect(w.render(CAMERA))
            assert set(found) <= MARKER_IDS
            hits += len(found) >= 2
        return in_fov / len(RATE_SEEDS), hits / in_fov
    finally:
        w.close()


def test_detection_rate_from_start_pose_a():
    fov, rate = _rates("a")
    assert fov == 1.0
    assert rate >= 0.95, f"two or more markers in {rate:.0%} of the poses"


def test_detection_rate_from_start_pose_b_is_as_measured():
    fov, rate = _rates("b")
    assert fov == pytest.approx(FOV_FRACTION_B, abs=0.03)
    assert rate == pytest.approx(RATE_IN_FOV_B, abs=0.05)


def test_a_view_is_found_for_every_pose_start_pose_b_misses():
    """Issue 14 (this replaces the xfail "detection rate from (6.1b) in view >= 95 %",
    measured 0.743: the fingers hide markers from (6.1b), a fact of the camera's place,
    not of the renderer). For every (6.3) pose of RATE_SEEDS that (6.1b) sees with fewer
    than two markers (the first 50: 26 s here), the planner's view for that pose
    (``ViewPlanner.view_for_pose``, rough: checked for +-2 cm) shows all three markers
    in the render, and vision accepts the pose from them within 1 mm of the truth."""
    from services.planner.viewpoint import ViewPlanner
    from services.vision.detector.pose import MarkerPoseEstimator

    planner, vision = ViewPlanner(CAMERA), MarkerPoseEstimator()
    q0 = np.asarray(START["b"])
    w = World()
    try:
        missed = []
        for seed in RATE_SEEDS[:50]:
            place(w, "b", seed)
            if len(detect(w.render(CAMERA))) < 2:
                missed.append(seed)
        assert len(missed) > 10  # the start view does miss poses (0.26 x 0.74 + 0.26)
        for seed in missed:
            H_ob = obj.random_object_pose(seed)
            view = planner.view_for_pose(q0, H_ob, rough=True)
            w.reset(view.q, np.asarray(HAND.q_h0), H_ob)
            image = w.render(CAMERA)
            assert set(detect(image)) == MARKER_IDS, f"seed {seed}"
            result = vision.estimate(image)
            assert result.ok, f"seed {seed}: {result.reason}"
            H_oc = np.linalg.solve(w.transform_camera_to_base(), H_ob)
            err = np.linalg.norm(result.transform_object_to_camera[:3, 3] - H_oc[:3, 3])
            assert err < 1e-3, f"seed {seed}: {err * 1e3:.2f} mm"
    finally:
        w.close()


# --------------------------------------------------------------------------- snapshot
def _check_truth(truth: dict, K: CameraIntrinsics) -> None:
    assert truth["intrinsics"] == {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
                                   "width": K.width, "height": K.height}
    assert truth["aruco_dictionary"] == obj.ARUCO_DICTIONARY
    assert hasattr(cv2.aruco, truth["aruco_dictionary"])
    assert {int(k) for k in truth["markers"]} == MARKER_IDS
    for mid, corners in truth["markers"].items():
        assert np.allclose(corners, MARKERS[int(mid)])
    H_oc, H_cb, H_ob = (np.array(truth[k]) for k in (
        "transform_object_to_camera", "transform_camera_to_base", "transform_object_to_base"))
    for H in (H_oc, H_cb, H_ob):
        assert H.shape == (4, 4)
        assert np.allclose(H[3], [0, 0, 0, 1])
        assert np.allclose(H[:3, :3] @ H[:3, :3].T, np.eye(3), atol=1e-9)
    assert np.allclose(H_oc, np.linalg.inv(H_cb) @ H_ob, atol=1e-12)


def test_snapshot_main_writes_consistent_files(tmp_path):
    assert snapshot.main(["--q0", "a", "--seed", "3", "--out", str(tmp_path),
                          "--scale", "0.5"]) == 0
    truth = json.loads((tmp_path / "truth.json").read_text())
    K = CAMERA.scaled(0.5)
    _check_truth(truth, K)
    assert np.allclose(truth["transform_object_to_base"], obj.random_object_pose(3),
                       atol=1e-6)
    image = cv2.imread(str(tmp_path / "image.png"))
    assert image.shape == (K.height, K.width, 3)
    found = detect(image)
    assert len(found) >= 2
    H_oc = np.array(truth["transform_object_to_camera"])
    for mid, corners in found.items():
        truth_px = project_points(np.array(truth["markers"][str(mid)]), H_oc, K)
        assert np.abs(corners - truth_px).max() < 2.0


def test_snapshot_cli_egl(tmp_path):
    out = tmp_path / "b"
    subprocess.run([sys.executable, "-m", "services.sim.snapshot", "--q0", "b", "--seed",
                    "0", "--out", str(out), "--scale", "0.25", "--renderer", "egl"],
                   check=True, capture_output=True, timeout=120)
    truth = json.loads((out / "truth.json").read_text())
    _check_truth(truth, CAMERA.scaled(0.25))
    assert truth["renderer"] == "egl" and truth["start_pose"] == "b"
    assert cv2.imread(str(out / "image.png")).shape == (256, 256, 3)
