"""The vision core: marker detection and PnP (3.6) on sim renders and synthetic corners."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.approach import approach_configurations, camera_goal
from models import grasp_object
from models.camera import project_points
from models.params import CAMERA, HAND, SCENARIO
from models.robot import Robot
from models.rotations import rotation_angle_between
from services.sim.world import World
from services.vision.detector import (
    DetectorConfig,
    MarkerPoseEstimator,
    VisionError,
    solve_pnp_candidates,
    to_gray,
)

MARKERS = grasp_object.marker_corners_object()
ALL_CORNERS = np.concatenate([MARKERS[m] for m in sorted(MARKERS)])
NORMAL = np.array([0.0, 1.0, 0.0])


def _errors(H: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation error [m], rotation error [deg])."""
    return (float(np.linalg.norm(H[:3, 3] - truth[:3, 3])),
            float(np.rad2deg(rotation_angle_between(H[:3, :3], truth[:3, :3]))))


# ----------------------------------------------------------------------- renders
@pytest.fixture(scope="module")
def world():
    w = World()
    yield w
    w.close()


def _render(world: World, q, H_obj, intrinsics=CAMERA):
    world.reset(np.asarray(q), np.asarray(HAND.q_h0), H_obj)
    image = world.render(intrinsics)
    truth = np.linalg.inv(world.transform_camera_to_base()) @ world.transform_object_to_base()
    return image, truth


@pytest.fixture(scope="module")
def start_frames(world):
    """Object poses of (6.3) seen from the start states (6.1a) and (6.1b): 0.65-0.9 m."""
    return [_render(world, q, grasp_object.random_object_pose(seed))
            for seed in range(4) for q in (SCENARIO.q0_a, SCENARIO.q0_b)]


@pytest.fixture(scope="module")
def near_frames(world):
    """The last frames of approaches towards 0.25 m above the grasp point (<= 0.4 m)."""
    robot = Robot()
    out = []
    for seed, q0 in ((10, SCENARIO.q0_a), (11, SCENARIO.q0_b), (12, SCENARIO.q0_a)):
        H_obj = grasp_object.random_object_pose(seed)
        qs = approach_configurations(robot, q0, H_obj, 12)
        for q in qs[-3:]:
            image, truth = _render(world, q, H_obj)
            if np.linalg.norm(truth[:3, 3]) <= 0.4:
                out.append((image, truth))
    assert len(out) >= 7
    return out


def test_start_poses_accuracy(start_frames) -> None:
    """From (6.1a)/(6.1b): markers found, median translation error <= 3 mm, no gross error."""
    est = MarkerPoseEstimator()
    t_err, found = [], 0
    for image, truth in start_frames:
        r = est.estimate(image)
        if r.ok:
            found += 1
            t, rot = _errors(r.transform_object_to_camera, truth)
            t_err.append(t)
            assert t < 0.01 and rot < 2.0
            assert r.n_points == 4 * len(r.marker_ids) >= 8
    assert found >= 6
    assert np.median(t_err) <= 0.003


def test_near_accuracy(near_frames) -> None:
    """Within 0.4 m: every frame detected, median errors <= 2 mm and <= 0.5 deg."""
    est = MarkerPoseEstimator()
    t_err, r_err = [], []
    for image, truth in near_frames:
        r = est.estimate(image)
        assert r.ok, r.reason
        t, rot = _errors(r.transform_object_to_camera, truth)
        t_err.append(t)
        r_err.append(rot)
    assert np.median(t_err) <= 0.002
    assert np.median(r_err) <= 0.5
    assert max(t_err) < 0.005


def test_scaled_image_uses_given_intrinsics(world) -> None:
    """A 512^2 render with the scaled intrinsics passed per call gives the right pose."""
    intr = CAMERA.scaled(0.5)
    image, truth = _render(world, SCENARIO.q0_b, grasp_object.random_object_pose(1), intr)
    r = MarkerPoseEstimator().estimate(image, intr)
    assert r.ok
    assert _errors(r.transform_object_to_camera, truth)[0] < 0.005


def test_object_out_of_view_is_no_detection(world) -> None:
    H_obj = grasp_object.random_object_pose(0)
    H_obj[:3, 3] = [-1.5, 0.0, 0.2]  # behind the robot
    image, _ = _render(world, SCENARIO.q0_a, H_obj)
    r = MarkerPoseEstimator().estimate(image)
    assert r.status == "no_detection" and r.transform_object_to_camera is None
    assert r.reason == "no_markers" and r.marker_ids == []


@pytest.mark.parametrize("fill", ["black", "white", "noise"])
def test_blank_images_are_no_detection(fill: str) -> None:
    if fill == "noise":
        image = np.random.default_rng(0).integers(0, 256, (1024, 1024, 3), dtype=np.uint8)
    else:
        image = np.full((1024, 1024, 3), 0 if fill == "black" else 255, dtype=np.uint8)
    r = MarkerPoseEstimator().estimate(image)
    assert r.status == "no_detection" and r.transform_object_to_camera is None


def test_single_marker_on_renders(start_frames, near_frames) -> None:
    """One marker alone: a correct pose when near, an explicit rejection when far.

    Near (<= 0.4 m) the predicted sigma of one 40 mm marker is 2-3 mm: accepted, within
    6 mm. From the start poses (0.65-0.9 m) it is 4-15 mm: rejected as ill-conditioned
    or ambiguous, never a pose.
    """
    single = MarkerPoseEstimator({2: MARKERS[2]})
    near_ok = 0
    for image, truth in near_frames:
        r = single.estimate(image)
        if r.ok:
            near_ok += 1
            t, rot = _errors(r.transform_object_to_camera, truth)
            assert t < 0.006 and rot < 2.0
            assert r.marker_ids == [2] and r.n_points == 4
    assert near_ok >= len(near_frames) // 2
    far_seen = 0
    for image, _ in start_frames:
        r = single.estimate(image)
        if 2 in r.corners_px:
            far_seen += 1
            assert r.status == "no_detection"
            assert r.reason in ("ill_conditioned", "ambiguous")
    assert far_seen >= 4


def test_two_stage_detection_equals_full_resolution(start_frames, near_frames) -> None:
    """Locate at half size, detect in boxes at full size: the same corners as full size.

    Also on the near frames where a finger touches a marker's quiet zone (there the
    half-size corners alone are 5-6 px off). The boxes are a fraction of the image.
    """
    fast = MarkerPoseEstimator()
    full = MarkerPoseEstimator(config=DetectorConfig(detection_scale=1))
    fractions = []
    for image, _ in start_frames + near_frames:
        gray = to_gray(image)
        a, b = fast.detect(gray), full.detect(gray)
        assert sorted(a) == sorted(b) and a
        for m in b:
            np.testing.assert_array_equal(a[m], b[m])
        assert fast.last_roi is not None and full.last_roi is None
        fractions.append(sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in fast.last_roi)
                         / gray.size)
    assert np.median(fractions) < 0.4


def test_ids_not_in_the_map_are_ignored(near_frames) -> None:
    image, _ = near_frames[0]
    r = MarkerPoseEstimator({42: MARKERS[1]}).estimate(image)
    assert r.status == "no_detection" and r.reason == "no_markers" and not r.corners_px


# ----------------------------------------------------------------- synthetic corners
def _random_view(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    """H_c^o looking at object point ``centre`` from 0.25-0.8 m, tilted up to 60 deg."""
    distance = rng.uniform(0.25, 0.8)
    tilt = rng.uniform(0.0, np.deg2rad(60.0))
    axis = np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), 0.0, np.sin(a)])
    # camera frame with z_c = -y_o (looking down onto the marker face), then tilted
    R_o_c = np.column_stack(([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]))
    R_o_c = Rotation.from_rotvec(tilt * axis).as_matrix() @ R_o_c
    R_o_c = R_o_c @ Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)).as_matrix()
    H_c_in_o = np.eye(4)
    H_c_in_o[:3, :3] = R_o_c
    H_c_in_o[:3, 3] = centre - distance * R_o_c[:, 2]
    return np.linalg.inv(H_c_in_o)


def _corners(H: np.ndarray, ids, rng, noise_px: float) -> dict[int, np.ndarray]:
    return {m: project_points(MARKERS[m], H, CAMERA) + rng.normal(0, noise_px, (4, 2))
            for m in ids}


def test_single_marker_guard_never_returns_a_wrong_pose() -> None:
    """200 oblique single-marker views, 0.3 px noise: EPnP alone is often wrong, we never are.

    "Wrong" is > 20 mm or > 5 deg; the estimator must return a correct pose or reject.
    """
    rng = np.random.default_rng(7)
    est = MarkerPoseEstimator({1: MARKERS[1]})
    K = CAMERA.matrix()
    wrong_epnp = wrong = accepted = 0
    for _ in range(200):
        H = _random_view(rng, MARKERS[1].mean(axis=0))
        corners = _corners(H, [1], rng, 0.3)
        ok, rvec, tvec = cv2.solvePnP(MARKERS[1], corners[1], K, None,
                                      flags=cv2.SOLVEPNP_EPNP)
        H_epnp = np.eye(4)
        H_epnp[:3, :3], H_epnp[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        t, rot = _errors(H_epnp, H)
        wrong_epnp += (t > 0.02 or rot > 5.0)
        r = est.estimate_from_corners(corners)
        if r.ok:
            accepted += 1
            t, rot = _errors(r.transform_object_to_camera, H)
            wrong += (t > 0.02 or rot > 5.0)
    assert wrong_epnp >= 20  # the hazard is real on this set
    assert wrong == 0
    assert accepted >= 40  # and the guard still lets well-conditioned views through


def test_ambiguity_margin_rejects_coin_tosses() -> None:
    """Without the conditioning gate, the ambiguity test alone removes most wrong branches.

    Same 200 single-marker views: with ``ambiguity_margin_px`` 0 (off) the lowest-RMS
    choice is wrong in many views; with the default margin at least half of those are
    rejected as ambiguous instead.
    """
    def wrong_and_ambiguous(margin: float) -> tuple[int, int]:
        cfg = DetectorConfig(max_translation_std=np.inf, max_rotation_std=np.inf,
                             ambiguity_margin_px=margin)
        est = MarkerPoseEstimator({1: MARKERS[1]}, config=cfg)
        rng = np.random.default_rng(7)
        wrong = ambiguous = 0
        for _ in range(200):
            H = _random_view(rng, MARKERS[1].mean(axis=0))
            r = est.estimate_from_corners(_corners(H, [1], rng, 0.3))
            if r.ok:
                t, rot = _errors(r.transform_object_to_camera, H)
                wrong += (t > 0.02 or rot > 5.0)
            ambiguous += r.reason == "ambiguous"
        return wrong, ambiguous

    wrong_off, ambiguous_off = wrong_and_ambiguous(0.0)
    wrong_on, ambiguous_on = wrong_and_ambiguous(DetectorConfig().ambiguity_margin_px)
    assert ambiguous_off == 0 and wrong_off >= 10
    assert ambiguous_on >= 10
    assert wrong_on <= wrong_off // 2


def test_all_markers_always_correct_with_noise() -> None:
    """Three markers, 200 views, 0.3 px noise: always accepted, errors < 3 mm and 2 deg."""
    rng = np.random.default_rng(3)
    est = MarkerPoseEstimator()
    centre = ALL_CORNERS.mean(axis=0)
    r_err = []
    for _ in range(200):
        H = _random_view(rng, centre)
        r = est.estimate_from_corners(_corners(H, [1, 2, 3], rng, 0.3))
        assert r.ok, r.reason
        t, rot = _errors(r.transform_object_to_camera, H)
        assert t < 0.003 and rot < 2.0
        assert r.n_points == 12 and r.marker_ids == [1, 2, 3]
        r_err.append(rot)
    assert np.median(r_err) < 0.5


def test_ippe_returns_both_branches_and_lowest_rms_wins() -> None:
    """The candidates contain the true pose and its planar mirror; the true one is chosen."""
    rng = np.random.default_rng(11)
    H = _random_view(rng, MARKERS[3].mean(axis=0))
    corners = _corners(H, [3], rng, 0.0)
    cands = solve_pnp_candidates(MARKERS[3], corners[3], CAMERA.matrix(), NORMAL)
    ippe = [c for c in cands if c.method.startswith("ippe")]
    assert len(ippe) == 2
    assert rotation_angle_between(ippe[0].transform_object_to_camera[:3, :3],
                                  ippe[1].transform_object_to_camera[:3, :3]) > np.deg2rad(3)
    best = min((c for c in cands if c.valid), key=lambda c: c.rms_px)
    assert _errors(best.transform_object_to_camera, H)[0] < 1e-4
    assert best.rms_px < 1e-3


def test_an_outlier_marker_is_left_out() -> None:
    """One marker's corners moved by a few px (a fingertip on its quiet zone): dropped."""
    rng = np.random.default_rng(5)
    H = _random_view(rng, ALL_CORNERS.mean(axis=0))
    corners = _corners(H, [1, 2, 3], rng, 0.2)
    corners[3] = corners[3] + np.array([[-4.0, 3.0], [-3.0, -3.5], [4.0, 0.5], [9.0, 0.5]])
    r = MarkerPoseEstimator().estimate_from_corners(corners)
    assert r.ok and r.rejected_ids == [3] and r.marker_ids == [1, 2]
    assert _errors(r.transform_object_to_camera, H)[0] < 0.003


def test_markers_seen_from_behind_are_rejected() -> None:
    """Corners of a pose showing the back of the marker plane: no valid solution."""
    rng = np.random.default_rng(2)
    H = _random_view(rng, ALL_CORNERS.mean(axis=0))
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("x", np.pi).as_matrix()  # y_o -> -y_o
    flip[:3, 3] = [0.0, 2 * grasp_object.TOP_OF_BASE_Y, 0.0]  # keep the marker plane
    H_back = H @ flip
    pts = ALL_CORNERS @ H_back[:3, :3].T + H_back[:3, 3]
    assert np.all(pts[:, 2] > 0)
    corners = {m: project_points(MARKERS[m], H_back, CAMERA) for m in MARKERS}
    r = MarkerPoseEstimator().estimate_from_corners(corners)
    assert r.status == "no_detection" and r.transform_object_to_camera is None


def test_too_few_points_and_large_error_are_rejected() -> None:
    rng = np.random.default_rng(4)
    H = _random_view(rng, ALL_CORNERS.mean(axis=0))
    corners = _corners(H, [1, 2, 3], rng, 0.0)
    est = MarkerPoseEstimator(config=DetectorConfig(min_points=12))
    r = est.estimate_from_corners({1: corners[1], 2: corners[2]})
    assert r.reason == "too_few_points" and not r.ok
    noisy = _corners(H, [1, 2, 3], rng, 4.0)
    r = MarkerPoseEstimator().estimate_from_corners(noisy)
    assert not r.ok and r.reason in ("reprojection_error", "ill_conditioned", "ambiguous")


# ----------------------------------------------------------------------- helpers
def test_to_gray_encodings() -> None:
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (8, 9, 3), dtype=np.uint8)
    ref = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    assert np.array_equal(to_gray(bgr), ref)
    assert np.array_equal(to_gray(bgr[:, :, ::-1].copy(), "rgb8"), ref)
    assert np.array_equal(to_gray(cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA), "bgra8"), ref)
    assert np.array_equal(to_gray(ref[:, :, None], "mono8"), ref)
    with pytest.raises(VisionError):
        to_gray(bgr.astype(np.float32))
    with pytest.raises(VisionError):
        to_gray(rng.integers(0, 256, (8, 9, 2), dtype=np.uint8))


def test_config_validation() -> None:
    with pytest.raises(VisionError, match="dictionary"):
        DetectorConfig(dictionary="DICT_NOPE")
    with pytest.raises(VisionError, match="min_points"):
        DetectorConfig(min_points=3)
    with pytest.raises(VisionError, match="corners"):
        MarkerPoseEstimator({1: np.zeros((3, 3))})


def test_approach_goal_is_reached() -> None:
    """The benchmark's IK puts the camera 0.25 m above the grasp point, looking down."""
    robot = Robot()
    H_obj = grasp_object.random_object_pose(3)
    q0 = np.asarray(SCENARIO.q0_b)
    qs = approach_configurations(robot, q0, H_obj, 5)
    goal = camera_goal(H_obj, robot.fk(q0, "camera"))
    H_end = robot.fk(qs[-1], "camera")
    assert np.allclose(qs[0], q0)
    assert np.linalg.norm(H_end[:3, 3] - goal[:3, 3]) < 1e-3
    assert H_end[2, 2] < -0.999


def test_half_resolution_camera_gives_start_poses() -> None:
    """A camera scaled to 512 px accepts the start-pose views a 1024 px camera accepts
    (conditioning limits scale with the focal length) and stays within 15 mm."""
    import numpy as np

    from models import grasp_object
    from models.params import CAMERA, HAND, SCENARIO
    from services.sim.world import World
    from services.vision.detector import MarkerPoseEstimator

    world = World()
    est = MarkerPoseEstimator()
    K = CAMERA.scaled(0.5)
    ok = 0
    try:
        for seed in (0, 1, 2, 4, 5, 6):
            world.reset(np.asarray(SCENARIO.q0_a), np.asarray(HAND.q_h0),
                        grasp_object.random_object_pose(seed))
            truth = np.linalg.inv(world.transform_camera_to_base()) @ \
                world.transform_object_to_base()
            r = est.estimate(world.render(K), K)
            if r.status == "ok":
                ok += 1
                err = np.linalg.norm(r.transform_object_to_camera[:3, 3] - truth[:3, 3])
                assert err < 0.015
    finally:
        world.close()
    assert ok >= 5
