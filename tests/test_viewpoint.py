"""services.planner.viewpoint: the camera pose construction, the view for a pose and the
search, against the models they rest on (projection, IK, FK). The check against
renders and vision: test_a_view_is_found_for_every_pose_start_pose_b_misses in
tests/test_sim_camera.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models import grasp_object as obj
from models.camera import project
from models.params import CAMERA, LIMITS, SCENARIO
from services.planner.viewpoint import (
    MARKER_CENTROID_OBJECT,
    ViewConfig,
    ViewError,
    ViewPlanner,
    camera_pose_looking_at,
    search_hypotheses,
)
from services.vision.detector.config import DetectorConfig

Q0 = {"a": np.asarray(SCENARIO.q0_a), "b": np.asarray(SCENARIO.q0_b)}


@pytest.fixture(scope="module")
def planner() -> ViewPlanner:
    return ViewPlanner(CAMERA)


@pytest.mark.parametrize("roll", [-0.4, 0.0, 0.3])
def test_the_camera_looks_at_the_target_from_where_it_is_told(roll) -> None:
    """Rotation orthonormal; position at the distance, elevation and azimuth; the target
    at the centre column and row target_row x height whatever the roll; image down
    towards the robot without roll."""
    target = np.array([0.7, 0.1, 0.25])
    H = camera_pose_looking_at(target, 0.5, math.radians(60), math.radians(20), roll,
                               CAMERA, 0.3)
    R, p = H[:3, :3], H[:3, 3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    d = p - target
    assert np.linalg.norm(d) == pytest.approx(0.5)
    assert math.degrees(math.asin(d[2] / 0.5)) == pytest.approx(60.0)
    towards_base = -target[:2] / np.linalg.norm(target[:2])
    horizontal = d[:2] / np.linalg.norm(d[:2])
    cross = towards_base[0] * horizontal[1] - towards_base[1] * horizontal[0]
    assert math.degrees(math.atan2(cross, towards_base @ horizontal)) == pytest.approx(20.0)
    uv = project(R.T @ (target - p), CAMERA)
    np.testing.assert_allclose(uv, [CAMERA.cx, 0.3 * CAMERA.height], atol=1e-9)
    if roll == 0.0:
        assert R[:2, 1] @ horizontal > 0.5  # image down: towards the robot


def test_the_checks_are_stricter_than_vision() -> None:
    """The predicted 1-sigma a view must reach is at most half of vision's acceptance."""
    cfg, vision = ViewConfig(), DetectorConfig()
    assert cfg.max_translation_std <= 0.5 * vision.max_translation_std_multi
    assert math.radians(cfg.max_rotation_std_deg) <= 0.5 * vision.max_rotation_std_multi + 1e-12
    assert cfg.min_markers == len(obj.MARKER_CENTRES)


@pytest.mark.parametrize("q0", ["a", "b"])
def test_a_view_for_a_pose_is_reachable_and_sees_every_marker(planner, q0) -> None:
    """For (6.3) poses: the view's joints are inside the limits by the margin, FK of its
    joints is its camera pose, it sees all markers of the pose and of the pose shifted by
    +-2 cm (rough), within the conditioning limits, and its move time is the slowest
    joint's at qd_max."""
    cfg = planner.config
    q_lim = np.asarray(LIMITS.q_max)
    for seed in range(6):
        H_ob = obj.random_object_pose(seed)
        view = planner.view_for_pose(Q0[q0], H_ob, rough=True)
        assert np.all(np.abs(view.q) <= q_lim * (1 - cfg.ik_margin) + 1e-9)
        np.testing.assert_allclose(planner.robot.fk(view.q, "camera"),
                                   view.transform_camera_to_base, atol=1e-9)
        assert view.markers_seen == tuple(sorted(obj.MARKER_CENTRES))
        for dx, dy in ((0.02, 0.0), (-0.02, 0.0), (0.0, 0.02), (0.0, -0.02)):
            H = H_ob.copy()
            H[:2, 3] += (dx, dy)
            assert len(planner.seen_markers(view.transform_camera_to_base, H)) == 3
        assert view.translation_std <= cfg.max_translation_std
        assert view.rotation_std <= math.radians(cfg.max_rotation_std_deg)
        np.testing.assert_allclose(view.target_in_base,
                                   H_ob[:3, :3] @ MARKER_CENTROID_OBJECT + H_ob[:3, 3])
        assert view.move_time_s == pytest.approx(
            np.max(np.abs(view.q - Q0[q0]) / np.asarray(LIMITS.qd_max)))


def test_the_quickest_passing_view_is_chosen(planner) -> None:
    """No candidate that passes the checks is quicker to reach than the chosen one: a
    second planner with a grid of only the chosen view's neighbours in move time is
    not quicker (a brute-force check over the candidate grid)."""
    q0, H_ob = Q0["b"], obj.random_object_pose(4)
    view = planner.view_for_pose(q0, H_ob)
    cfg = planner.config
    for params, H_cam in planner._candidates(view.target_in_base, cfg.distances_m):
        q = planner._joints(H_cam, q0)
        if q is None or planner.move_time(q0, q) >= view.move_time_s - 1e-9:
            continue
        seen = planner.seen_markers(H_cam, H_ob)
        std_t, std_r = planner.predicted_std(H_cam, H_ob, seen)
        assert (len(seen) < cfg.min_markers or std_t > cfg.max_translation_std
                or std_r > math.radians(cfg.max_rotation_std_deg)), params


def test_no_view_of_an_object_out_of_reach(planner) -> None:
    """An object 3 m away: no candidate is reachable, ViewError."""
    H = obj.random_object_pose(0)
    H[:3, 3] = (3.0, 0.0, 0.2)
    with pytest.raises(ViewError):
        planner.view_for_pose(Q0["a"], H)


def test_the_search_finds_a_pose_the_start_view_misses(planner) -> None:
    """A pose the start view (6.1b) does not see (fewer than two markers): the first
    search view sees it, and covers only hypotheses the start view misses. Once every
    hypothesis is covered, the search says so."""
    q0 = Q0["b"]
    H_c0 = planner.robot.fk(q0, "camera")
    hyps = search_hypotheses(planner.config)
    assert len(hyps) == 45
    seen0 = planner.covered(H_c0, hyps)
    assert 0 < seen0.sum() < len(hyps)
    missed = next(s for s in range(50)
                  if len(planner.seen_markers(H_c0, obj.random_object_pose(s))) < 2)
    view = planner.search_view(q0, [q0])
    assert view.source == "search" and view.covers > 0
    assert len(planner.seen_markers(view.transform_camera_to_base,
                                    obj.random_object_pose(missed))) >= 2
    covered = planner.covered(view.transform_camera_to_base, hyps)
    assert view.covers == int((covered & ~seen0).sum())
    with pytest.raises(ViewError, match="cover all"):
        planner.search_view(q0, [q0], hypotheses=[h for h, s in zip(hyps, seen0, strict=True)
                                                  if s])


def test_a_move_keeps_the_target_once_it_is_in_view(planner) -> None:
    """In view throughout, or coming into view and staying: kept; in view, out of it and
    back: not kept; never in view: not kept."""
    H_ob = obj.random_object_pose(4)
    view = planner.view_for_pose(Q0["b"], H_ob)
    q_in = view.q
    q_out = q_in.copy()
    q_out[0] += math.radians(90.0)  # the camera turned away about the base's axis
    target = view.target_in_base
    assert planner.keeps_in_view(np.array([q_in, q_in, q_in]), target)
    assert planner.keeps_in_view(np.array([q_out, q_in, q_in]), target)
    assert not planner.keeps_in_view(np.array([q_in, q_out, q_in]), target)
    assert not planner.keeps_in_view(np.array([q_out, q_out]), target)


def test_a_move_must_keep_the_hand_clear_above_the_target(planner) -> None:
    """The chosen view's joints are clear of its target; the same joints for a target
    raised to just below the fingertips are not (the clearance is 0.15 m)."""
    H_ob = obj.random_object_pose(4)
    view = planner.view_for_pose(Q0["b"], H_ob)
    path = np.array([Q0["b"], view.q])
    assert planner.clear_of_target(path, view.target_in_base)
    raised = np.asarray(view.target_in_base, dtype=float).copy()
    hand_z = planner.robot.fk(view.q, "hand")[2, 3]
    raised[2] = hand_z - 0.1
    assert not planner.clear_of_target(path, raised)


def test_views_keep_links_5_and_7_apart_in_the_sim(planner) -> None:
    """Every view chosen for (6.3) poses (and the search's first) has |q6| <= q6_max_deg,
    and PyBullet's closest points of links 5 and 7 at the view are more than 3 mm apart
    (at q6 = 114 deg, a view bench.e2e took before the bound, they overlap by 2.6 mm)."""
    import pybullet as pb

    from models.params import HAND
    from services.sim.world import World

    w = World(renderer="tiny")
    try:
        l5, l7 = w.link_index["iiwa_link_5"], w.link_index["iiwa_link_7"]

        def gap(q: np.ndarray) -> float:
            w.reset(q, np.asarray(HAND.q_h0), obj.random_object_pose(0))
            pts = pb.getClosestPoints(w.robot, w.robot, 0.05, l5, l7, physicsClientId=w.client)
            return min((p[8] for p in pts), default=0.05)

        folded = np.deg2rad([58.7, 21.0, -29.0, -34.2, -37.5, 114.0, 151.5])
        assert gap(folded) < 0.0  # the old search view of (6.1b) seed 6
        views = [planner.view_for_pose(Q0[q0], obj.random_object_pose(seed), rough=True)
                 for q0 in ("a", "b") for seed in range(4)]
        views.append(planner.search_view(Q0["b"], [Q0["b"]]))
        for v in views:
            assert abs(v.q[5]) <= math.radians(planner.config.q6_max_deg) + 1e-12
            assert gap(v.q) > 0.003, np.degrees(v.q)
    finally:
        w.close()
