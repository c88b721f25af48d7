"""Tests of models/camera.py: pinhole model (3.1)-(3.5) and the PyBullet camera matrices.

The PyBullet tests render spheres at known world positions with ER_TINY_RENDERER and
check that their pixel centroids match ``project``: the projection matrix must realise
fx, fy, cx, cy exactly, principal-point offset and row order included.
"""

from __future__ import annotations

import cv2
import numpy as np
import pybullet as p
import pytest

from models.camera import (
    TRANSFORM_OPENCV_TO_OPENGL,
    backproject,
    depth_from_zbuffer,
    opengl_projection_matrix,
    project,
    project_points,
    pybullet_view_matrix,
    transform_opencv_to_opengl,
)
from models.params import CAMERA, CameraIntrinsics
from models.rotations import homogeneous, invert_homogeneous, rot_x, rot_y, rot_z

NEAR, FAR = 0.05, 5.0


def look_at_opencv(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera pose H_0^c (OpenCV axes: z toward target, y roughly -up)."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    y = -up + (up @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return homogeneous(np.column_stack((x, y, z)), eye)


# ---------------------------------------------------------------- pinhole (3.1)-(3.5)
def test_project_known_values_and_shapes():
    K = CameraIntrinsics(fx=100.0, fy=200.0, cx=50.0, cy=40.0, width=100, height=80)
    pts = np.array([[0.0, 0.0, 1.0], [0.1, -0.2, 2.0], [1.0, 1.0, 0.5]])
    np.testing.assert_allclose(project(pts, K), [[50.0, 40.0], [55.0, 20.0], [250.0, 440.0]])
    assert project(pts[1], K).shape == (2,)
    np.testing.assert_allclose(project(pts[1], K), [55.0, 20.0])
    with pytest.raises(ValueError):
        project(np.zeros((3, 2)), K)


def test_points_behind_camera_project_to_nan():
    pts = np.array([[0.1, 0.1, 1.0], [0.1, 0.1, 0.0], [0.1, 0.1, -1.0]])
    uv = project(pts, CAMERA)
    assert np.all(np.isfinite(uv[0]))
    assert np.all(np.isnan(uv[1:]))


def test_project_points_matches_formula_and_opencv():
    """(3.5) with H_c^o equals cv2.projectPoints (no distortion, Table A.4)."""
    rng = np.random.default_rng(0)
    pts_o = rng.uniform(-0.1, 0.1, size=(20, 3))
    R = rot_z(0.3) @ rot_x(-0.4) @ rot_y(0.2)
    t = np.array([0.05, -0.03, 0.7])
    H = homogeneous(R, t)
    uv = project_points(pts_o, H, CAMERA)
    # (3.4), (3.5) written out.
    P3 = CAMERA.matrix() @ H[:3, :]
    hom = (P3 @ np.column_stack((pts_o, np.ones(20))).T).T
    np.testing.assert_allclose(uv, hom[:, :2] / hom[:, 2:], rtol=1e-12)
    rvec, _ = cv2.Rodrigues(R)
    uv_cv, _ = cv2.projectPoints(pts_o, rvec, t, CAMERA.matrix(), np.zeros(5))
    np.testing.assert_allclose(uv, uv_cv.reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(project_points(pts_o, H[:3, :], CAMERA), uv)


def test_backproject_inverts_project():
    rng = np.random.default_rng(1)
    pts = np.column_stack((rng.uniform(-0.3, 0.3, (10, 2)), rng.uniform(0.2, 2.0, 10)))
    np.testing.assert_allclose(
        backproject(project(pts, CAMERA), pts[:, 2], CAMERA), pts, rtol=1e-12, atol=1e-14
    )
    on_axis = backproject([[CAMERA.cx, CAMERA.cy]], 1.5, CAMERA)
    np.testing.assert_allclose(on_axis, [[0.0, 0.0, 1.5]], atol=1e-15)


# ---------------------------------------------------------------- OpenGL / PyBullet matrices
def test_opencv_to_opengl_constant():
    np.testing.assert_array_equal(TRANSFORM_OPENCV_TO_OPENGL, np.diag([1.0, -1.0, -1.0]))
    assert transform_opencv_to_opengl is TRANSFORM_OPENCV_TO_OPENGL
    with pytest.raises(ValueError):
        TRANSFORM_OPENCV_TO_OPENGL[0, 0] = 2.0


@pytest.mark.parametrize(
    ("eye", "target"),
    [((1.0, 0.5, 1.2), (0.6, 0.0, 0.2)), ((0.0, -1.0, 0.3), (0.2, 0.4, 0.1))],
)
def test_view_matrix_matches_pybullet_compute_view_matrix(eye, target):
    H_wc = look_at_opencv(eye, target)
    ours = np.array(pybullet_view_matrix(H_wc))
    ref = np.array(p.computeViewMatrix(eye, target, [0.0, 0.0, 1.0]))
    np.testing.assert_allclose(ours, ref, atol=1e-6)  # PyBullet returns float32
    # Column-major: reshaped row-wise it is V^T; V maps world to the OpenGL camera.
    V = ours.reshape(4, 4).T
    np.testing.assert_allclose(
        V[:3, :3], TRANSFORM_OPENCV_TO_OPENGL @ invert_homogeneous(H_wc)[:3, :3], atol=1e-12
    )


def test_projection_matrix_centred_equals_pybullet_fov_matrix():
    """With fx = fy and the principal point at the TinyRenderer centre, our matrix is
    PyBullet's computeProjectionMatrixFOV."""
    W, H, fov_deg = 320, 240, 50.0
    f = H / (2.0 * np.tan(np.deg2rad(fov_deg) / 2.0))
    K = CameraIntrinsics(fx=f, fy=f, cx=W / 2.0, cy=H / 2.0 - 1.0, width=W, height=H)
    ours = opengl_projection_matrix(K, NEAR, FAR)
    ref = p.computeProjectionMatrixFOV(fov_deg, W / H, NEAR, FAR)
    assert len(ours) == 16
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-7)


def test_projection_matrix_renderer_variants_and_validation():
    tiny = np.array(opengl_projection_matrix(CAMERA, NEAR, FAR)).reshape(4, 4).T
    gl = np.array(opengl_projection_matrix(CAMERA, NEAR, FAR, renderer="opengl")).reshape(4, 4).T
    # Same except a half pixel in the principal point: +1/2 in u, -1/2 in v.
    np.testing.assert_allclose(tiny[0, 2] - gl[0, 2], 2 * 0.5 / CAMERA.width, atol=1e-15)
    np.testing.assert_allclose(gl[1, 2] - tiny[1, 2], -2 * 0.5 / CAMERA.height, atol=1e-15)
    with pytest.raises(ValueError):
        opengl_projection_matrix(CAMERA, 1.0, 0.5)
    with pytest.raises(ValueError):
        opengl_projection_matrix(CAMERA, NEAR, FAR, renderer="vulkan")  # type: ignore[arg-type]


def test_depth_from_zbuffer_inverts_projection_depth():
    P = np.array(opengl_projection_matrix(CAMERA, NEAR, FAR)).reshape(4, 4).T
    z = np.array([0.06, 0.3, 1.0, 4.9])
    clip = P @ np.vstack((np.zeros((2, 4)), -z, np.ones(4)))  # OpenGL: z_gl = -z
    zbuf = 0.5 * (clip[2] / clip[3]) + 0.5
    np.testing.assert_allclose(depth_from_zbuffer(zbuf, NEAR, FAR), z, rtol=1e-12)


# ---------------------------------------------------------------- rendering with PyBullet
COLOURS = {
    "red": (1.0, 0.0, 0.0),
    "green": (0.0, 1.0, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "yellow": (1.0, 1.0, 0.0),
}
RADIUS = 0.025  # [m]


def colour_mask(rgb: np.ndarray, name: str) -> np.ndarray:
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return {
        "red": (r > g + 60) & (r > b + 60),
        "green": (g > r + 60) & (g > b + 60),
        "blue": (b > r + 60) & (b > g + 60),
        "yellow": (r > b + 60) & (g > b + 60) & (np.abs(r - g) < 50),
    }[name]


@pytest.fixture(scope="module")
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def render_sphere_centroids(client, intrinsics, H_wc, positions):
    """Render one sphere per colour at ``positions`` (world [m]) and return their pixel
    centroids (rows of (u, v)), the projected centres and the depth image [m]."""
    bodies = []
    try:
        for pos, rgb in zip(positions, COLOURS.values(), strict=False):
            vis = p.createVisualShape(
                p.GEOM_SPHERE, radius=RADIUS, rgbaColor=[*rgb, 1.0], physicsClientId=client
            )
            bodies.append(
                p.createMultiBody(0.0, -1, vis, basePosition=list(pos), physicsClientId=client)
            )
        _, _, rgba, zbuf, _ = p.getCameraImage(
            intrinsics.width,
            intrinsics.height,
            viewMatrix=pybullet_view_matrix(H_wc),
            projectionMatrix=opengl_projection_matrix(intrinsics, NEAR, FAR),
            renderer=p.ER_TINY_RENDERER,
            physicsClientId=client,
        )
    finally:
        for body in bodies:
            p.removeBody(body, physicsClientId=client)
    rgb = np.reshape(np.asarray(rgba, dtype=np.uint8), (intrinsics.height, intrinsics.width, 4))
    depth = depth_from_zbuffer(np.reshape(zbuf, (intrinsics.height, intrinsics.width)), NEAR, FAR)
    pts_c = (np.asarray(positions) - H_wc[:3, 3]) @ H_wc[:3, :3]  # R^T (p - d)
    expected = project(pts_c, intrinsics)
    centroids = []
    for name in list(COLOURS)[: len(positions)]:
        rows, cols = np.nonzero(colour_mask(rgb, name))
        assert rows.size > 30, f"{name} sphere not visible"
        assert rows.min() > 0 and cols.min() > 0, f"{name} sphere touches the border"
        assert rows.max() < intrinsics.height - 1 and cols.max() < intrinsics.width - 1
        centroids.append((cols.mean(), rows.mean()))
    return np.array(centroids), expected, depth, pts_c


def scene(target):
    offsets = np.array(
        [[0.0, 0.0, 0.0], [0.12, 0.1, 0.02], [-0.1, 0.13, -0.03], [0.05, -0.14, 0.05]]
    )
    return np.asarray(target) + offsets


@pytest.mark.parametrize(
    ("intrinsics", "eye", "target"),
    [
        (CAMERA.scaled(0.25), (1.1, 0.4, 0.9), (0.65, 0.05, 0.2)),
        (CAMERA.scaled(0.25), (0.2, -0.5, 0.7), (0.7, 0.1, 0.25)),
        # Off-centre principal point, fx != fy, non-square image.
        (
            CameraIntrinsics(fx=230.0, fy=250.0, cx=78.3, cy=141.6, width=240, height=200),
            (1.0, 0.6, 0.8),
            (0.6, 0.0, 0.2),
        ),
        (
            CameraIntrinsics(fx=260.0, fy=255.0, cx=171.7, cy=52.2, width=220, height=180),
            (0.3, 0.7, 0.9),
            (0.7, 0.1, 0.2),
        ),
    ],
    ids=["table_A4_scaled_a", "table_A4_scaled_b", "offcentre_a", "offcentre_b"],
)
def test_rendered_centroids_match_projection(client, intrinsics, eye, target):
    H_wc = look_at_opencv(eye, target)
    centroids, expected, depth, pts_c = render_sphere_centroids(
        client, intrinsics, H_wc, scene(target)
    )
    err = centroids - expected
    assert np.abs(err).max() < 0.35, err  # sub-pixel: a half-pixel convention error fails
    assert np.abs(err.mean(axis=0)).max() < 0.15, err
    # The depth buffer, converted to metres, sees the sphere's front at about z - r.
    for (u, v), z in zip(expected, pts_c[:, 2], strict=True):
        assert depth[int(round(v)), int(round(u))] == pytest.approx(z - RADIUS, abs=3e-3)


def test_principal_point_shift_moves_the_image(client):
    """Shifting cx, cy by (dx, dy) shifts every rendered centroid by (dx, dy)."""
    base = CAMERA.scaled(0.25)
    shifted = CameraIntrinsics(
        fx=base.fx,
        fy=base.fy,
        cx=base.cx - 31.0,
        cy=base.cy + 23.0,
        width=base.width,
        height=base.height,
    )
    H_wc = look_at_opencv((1.1, 0.4, 0.9), (0.65, 0.05, 0.2))
    positions = scene((0.65, 0.05, 0.2))
    c0, _, _, _ = render_sphere_centroids(client, base, H_wc, positions)
    c1, e1, _, _ = render_sphere_centroids(client, shifted, H_wc, positions)
    np.testing.assert_allclose(c1 - c0, np.broadcast_to([-31.0, 23.0], c0.shape), atol=0.35)
    assert np.abs(c1 - e1).max() < 0.35


def test_project_jacobian_matches_finite_differences():
    from models.camera import project_jacobian

    rng = np.random.default_rng(3)
    pts = rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 1.0], size=(20, 3))
    uv, jac = project_jacobian(pts, CAMERA)
    np.testing.assert_allclose(uv, project(pts, CAMERA))
    h = 1e-7
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        fd = (project(pts + d, CAMERA) - project(pts - d, CAMERA)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, k], fd, rtol=1e-6, atol=1e-3)
    uv1, jac1 = project_jacobian(pts[0], CAMERA)
    assert uv1.shape == (2,) and jac1.shape == (2, 3)
    _, jac_behind = project_jacobian([0.0, 0.0, -1.0], CAMERA)
    assert np.all(np.isnan(jac_behind))


def test_image_margin_signs_and_shapes():
    from models.camera import image_margin

    lo, hi = (0.0, 0.0), (1024.0, 1024.0)
    assert image_margin([512.0, 100.0], lo, hi) == 100.0
    assert image_margin([-5.0, 500.0], lo, hi) == -5.0
    assert image_margin([500.0, 1030.0], lo, hi) == -6.0
    m = image_margin(np.array([[10.0, 20.0], [1000.0, 512.0]]), lo, hi)
    np.testing.assert_allclose(m, [10.0, 24.0])
    assert np.isnan(image_margin([np.nan, np.nan], lo, hi))
