"""models.visibility: the hand's occlusion mask against PyBullet renders of the hand, the
shapes' hull points, and the marker views against projections and renders."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from models import grasp_object as obj
from models.camera import project_points
from models.params import CAMERA, HAND, SCENARIO
from models.robot_description import Box, Cylinder
from models.visibility import HandOcclusion, VisibilityError, marker_views, shape_vertices
from services.sim.world import World

K = CAMERA.scaled(0.5)
FAR = np.eye(4)
FAR[:3, 3] = (5.0, 5.0, -5.0)  # the object out of every view


@pytest.fixture(scope="module")
def world():
    w = World(renderer="tiny")
    yield w
    w.close()


def _hand_pixels(world: World, q: np.ndarray) -> np.ndarray:
    """Pixels of a render (object far away) that show the robot: non-white."""
    world.reset(q, np.asarray(HAND.q_h0), FAR)
    return world.render(K).max(axis=2) < 200


@pytest.mark.parametrize("q0", ["a", "b"])
def test_the_mask_covers_exactly_the_rendered_hand(world, q0) -> None:
    """Every pixel the renderer shows of the hand lies in the mask, and the mask adds at
    most its one-cell border (measured: 1.0 % of the image at 2 px cells). The hand
    covers the same pixels from both start states (it is fixed to the camera)."""
    occ = HandOcclusion(K, cell_px=2.0)
    mask = cv2.resize(occ.mask, (K.width, K.height), interpolation=cv2.INTER_NEAREST) > 0
    hand = _hand_pixels(world, np.asarray(getattr(SCENARIO, f"q0_{q0}")))
    assert hand.mean() > 0.1  # the fingers do cover part of the image
    assert not np.any(hand & ~mask)
    assert (mask & ~hand).mean() < 0.015
    assert occ.covered_fraction() == pytest.approx(mask.mean())


def test_a_different_finger_configuration_moves_the_mask() -> None:
    """Fingers opened further (q_h of the pre-grasp) cover other pixels."""
    q_h = np.asarray(HAND.q_h0, dtype=float).copy()
    q_h[[1, 5]] -= 0.5
    a, b = HandOcclusion(K).mask, HandOcclusion(K, q_h=q_h).mask
    assert np.any(a != b)


def test_shape_vertices_bound_the_shape() -> None:
    """A box's 8 corners at its pose; a cylinder's prism contains its circle."""
    box = Box(size=(0.2, 0.4, 0.6), xyz=(1.0, 2.0, 3.0), rpy=(0.0, 0.0, np.pi / 2))
    v = shape_vertices(box)
    assert v.shape == (8, 3)
    np.testing.assert_allclose(v.min(axis=0), [0.8, 1.9, 2.7], atol=1e-12)  # x, y swap
    np.testing.assert_allclose(v.max(axis=0), [1.2, 2.1, 3.3], atol=1e-12)
    cyl = shape_vertices(Cylinder(radius=0.1, length=0.5))
    assert np.all(np.linalg.norm(cyl[:, :2], axis=1) >= 0.1)
    assert np.linalg.norm(cyl[:, :2], axis=1).max() < 0.1 / np.cos(np.pi / 16) + 1e-12
    np.testing.assert_allclose(sorted(set(np.round(cyl[:, 2], 12))), [-0.25, 0.25])


def _frontal(distance: float) -> np.ndarray:
    """H_c^o of a camera looking straight down at the markers' face, image centre on
    the markers' centroid, the object's x_o along the image's u."""
    centroid = np.concatenate(list(obj.marker_corners_object().values())).mean(axis=0)
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # y_o -> -z_c
    H = np.eye(4)
    H[:3, :3] = R
    H[:3, 3] = np.array([0.0, 0.0, distance]) - R @ centroid
    return H


def test_marker_views_against_the_projection() -> None:
    """Frontal at 0.5 m without the hand: every marker in the image, facing (tilt ~0),
    its corners the projection; shifted out of the image: negative margin; behind the
    camera: NaN corners, not seen."""
    H = _frontal(0.5)
    views = marker_views(H, CAMERA, None)
    assert sorted(views) == sorted(obj.MARKER_CENTRES)
    for mid, v in views.items():
        np.testing.assert_allclose(v.corners_px, project_points(
            obj.marker_corners_object()[mid], H, CAMERA), atol=1e-9)
        assert v.tilt < np.deg2rad(12.0) and v.image_margin_px > 100
        assert not v.occluded and v.seen(40.0, np.deg2rad(60.0), 20.0)
        assert v.side_px == pytest.approx(CAMERA.fx * obj.MARKER_SIZE / 0.5, rel=0.05)
    shifted = H.copy()
    shifted[0, 3] += 0.5
    assert all(v.image_margin_px < 0 for v in marker_views(shifted, CAMERA, None).values())
    behind = H.copy()
    behind[2, 3] = -0.5
    for v in marker_views(behind, CAMERA, None).values():
        assert np.isnan(v.corners_px).all() and not v.seen(0.0, np.pi, 0.0)
    with pytest.raises(VisibilityError):
        marker_views(np.full((4, 4), np.nan), CAMERA, None)


def _hits(hand: np.ndarray, corners_px: np.ndarray, grow_px: float) -> bool:
    """Whether hand pixels lie in the quad ``corners_px`` grown by ``grow_px``."""
    centre = corners_px.mean(axis=0)
    d = corners_px - centre
    grown = centre + d * (1.0 + grow_px / np.linalg.norm(d, axis=1, keepdims=True))
    quad = np.zeros(hand.shape, dtype=np.uint8)
    cv2.fillConvexPoly(quad, np.round(grown).astype(np.int32), 1)
    return bool(np.any(hand & (quad > 0)))


def test_occluded_markers_are_those_the_render_shows_covered(world) -> None:
    """From (6.1b), over the (6.3) poses: a marker the model calls unoccluded and inside
    is fully drawn in the render (its quad's pixels are not the hand's), and one the
    model calls covered has hand pixels within its quad grown by the quiet zone and
    the raster's rounding (mask and probe each round out to whole cells)."""
    occ = HandOcclusion(K)
    q0 = np.asarray(SCENARIO.q0_b)
    hand = _hand_pixels(world, q0)
    H_cb = world.transform_camera_to_base()
    n_covered = n_free = 0
    for seed in range(30):
        H_co = np.linalg.solve(H_cb, obj.random_object_pose(seed))
        for v in marker_views(H_co, K, occ).values():
            if not np.all(np.isfinite(v.corners_px)) or v.image_margin_px < 2:
                continue
            if v.occluded:
                n_covered += 1
                side = np.linalg.norm(v.corners_px - np.roll(v.corners_px, 1, 0), axis=1)
                grow = obj.MARKER_MARGIN / obj.MARKER_SIZE * side.max() + 3 * occ.cell_px
                assert _hits(hand, v.corners_px, grow), f"seed {seed} marker {v.marker_id}"
            else:
                n_free += 1
                assert not _hits(hand, v.corners_px, 0.0), f"seed {seed} marker {v.marker_id}"
    assert n_covered > 5 and n_free > 20
