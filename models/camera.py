"""Pinhole camera (3.1)-(3.5) and the OpenCV <-> OpenGL/PyBullet camera conventions.

Conventions:

* **OpenCV camera frame** (the thesis' frame c and everything in this project): x right,
  y down, z forward along the optical axis. Pixel coordinates (u, v): u right, v down,
  the *centre* of pixel (row j, column i) is at (u, v) = (i, j) (integer pixel centres,
  as in OpenCV and ``CameraIntrinsics.scaled``).
* **OpenGL camera frame** (PyBullet's view matrix): x right, y up, looking along -z.
  ``p_gl = TRANSFORM_OPENCV_TO_OPENGL @ p_cv`` with diag(1, -1, -1) (its own inverse).
* Points with z <= 0 (on or behind the camera plane) project to **NaN** (no exception),
  so a batch with some points behind the camera still works; test with ``np.isnan``.
* Transforms are named ``transform_a_to_b``: the 4x4 H with ``p_b = H @ p_a``; e.g.
  ``transform_object_to_camera`` is the thesis' [R_c^o | t_c^o] and
  ``transform_camera_to_world`` is H_0^c.
* Matrices handed to PyBullet are flat lists of 16 floats in **column-major** order
  (``M.flatten(order="F")``), as ``computeViewMatrix`` returns them.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.errors import ModelError
from models.params import CameraIntrinsics

__all__ = [
    "TRANSFORM_OPENCV_TO_OPENGL",
    "backproject",
    "depth_from_zbuffer",
    "image_margin",
    "opengl_projection_matrix",
    "pose_std",
    "project",
    "project_jacobian",
    "project_points",
    "pybullet_view_matrix",
    "transform_opencv_to_opengl",
]

FloatArray = NDArray[np.float64]

#: Rotation from OpenCV camera axes to OpenGL camera axes (and back): diag(1, -1, -1).
TRANSFORM_OPENCV_TO_OPENGL: FloatArray = np.diag([1.0, -1.0, -1.0])
TRANSFORM_OPENCV_TO_OPENGL.setflags(write=False)
#: Lower-case alias of :data:`TRANSFORM_OPENCV_TO_OPENGL`.
transform_opencv_to_opengl = TRANSFORM_OPENCV_TO_OPENGL


def project(points_camera: ArrayLike, intrinsics: CameraIntrinsics) -> FloatArray:
    """Pinhole projection (3.2), (3.5) of points in the OpenCV camera frame [m] -> [px].

    ``points_camera`` has shape (N, 3) (or (3,)); returns (N, 2) (or (2,)) pixel
    coordinates (u, v) = (fx x / z + cx, fy y / z + cy). Rows with z <= 0 give NaN.
    """
    pts = np.asarray(points_camera, dtype=float)
    if pts.shape[-1] != 3:
        raise ModelError(f"points must have shape (N, 3), got {pts.shape}")
    x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
    in_front = z > 0.0
    z_safe = np.where(in_front, z, 1.0)
    u = np.where(in_front, intrinsics.fx * x / z_safe + intrinsics.cx, np.nan)
    v = np.where(in_front, intrinsics.fy * y / z_safe + intrinsics.cy, np.nan)
    return np.stack((u, v), axis=-1)


def project_jacobian(points_camera: ArrayLike, intrinsics: CameraIntrinsics
                     ) -> tuple[FloatArray, FloatArray]:
    """Pixels (3.5) of camera-frame points and their derivative d(u, v)/d p_c [px/m].

    ``points_camera`` (N, 3) or (3,) -> pixels (N, 2) and Jacobians (N, 2, 3) (or (2,)
    and (2, 3)); with p_c = (x, y, z): du/dp_c = (fx / z, 0, -fx x / z^2) and
    dv/dp_c = (0, fy / z, -fy y / z^2). Rows with z <= 0 give NaN in both.
    """
    pts = np.asarray(points_camera, dtype=float)
    if pts.shape[-1] != 3:
        raise ModelError(f"points must have shape (N, 3), got {pts.shape}")
    uv = project(pts, intrinsics)
    x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
    z_safe = np.where(z > 0.0, z, np.nan)
    jac = np.zeros(pts.shape[:-1] + (2, 3))
    jac[..., 0, 0] = intrinsics.fx / z_safe
    jac[..., 0, 2] = -intrinsics.fx * x / z_safe**2
    jac[..., 1, 1] = intrinsics.fy / z_safe
    jac[..., 1, 2] = -intrinsics.fy * y / z_safe**2
    jac[..., 0, 1] = np.where(z > 0.0, 0.0, np.nan)
    jac[..., 1, 0] = np.where(z > 0.0, 0.0, np.nan)
    return uv, jac


def image_margin(pixels: ArrayLike, image_min: ArrayLike, image_max: ArrayLike
                 ) -> FloatArray | float:
    """Signed distance [px] of pixels (N, 2) or (2,) to the image bounds (4.36).

    min(u - u_min, u_max - u, v - v_min, v_max - v): positive inside, negative outside,
    NaN for a NaN pixel (a point behind the camera). Returns (N,) or a float.
    """
    uv = np.asarray(pixels, dtype=float)
    if uv.shape[-1] != 2:
        raise ModelError(f"pixels must have shape (N, 2), got {uv.shape}")
    lo, hi = np.asarray(image_min, dtype=float), np.asarray(image_max, dtype=float)
    m = np.min(np.concatenate([uv - lo, hi - uv], axis=-1), axis=-1)
    return float(m) if m.ndim == 0 else m


def project_points(
    points_object: ArrayLike,
    transform_object_to_camera: ArrayLike,
    intrinsics: CameraIntrinsics,
) -> FloatArray:
    """s p~ = K [R_c^o | t_c^o] P~ (3.1)-(3.5): object-frame points (N, 3) [m] -> (N, 2) px.

    ``transform_object_to_camera`` is the 4x4 H_c^o (or the 3x4 [R | t] of (3.3)).
    Points behind the camera give NaN (see :func:`project`).
    """
    H = np.asarray(transform_object_to_camera, dtype=float)
    if H.shape not in ((4, 4), (3, 4)):
        raise ModelError(f"transform must be 4x4 or 3x4, got {H.shape}")
    pts = np.asarray(points_object, dtype=float)
    pts_c = pts @ H[:3, :3].T + H[:3, 3]
    return project(pts_c, intrinsics)


def backproject(px: ArrayLike, depth: ArrayLike, intrinsics: CameraIntrinsics) -> FloatArray:
    """Inverse of (3.5) at known depth: pixels (N, 2) and z [m] (N,) -> camera points (N, 3).

    ``depth`` is the z coordinate in the OpenCV camera frame (not the ray length);
    a scalar depth is broadcast to all pixels.
    """
    uv = np.asarray(px, dtype=float)
    if uv.shape[-1] != 2:
        raise ModelError(f"pixels must have shape (N, 2), got {uv.shape}")
    z = np.broadcast_to(np.asarray(depth, dtype=float), uv.shape[:-1])
    x = (uv[..., 0] - intrinsics.cx) / intrinsics.fx * z
    y = (uv[..., 1] - intrinsics.cy) / intrinsics.fy * z
    return np.stack((x, y, z), axis=-1)


def opengl_projection_matrix(
    intrinsics: CameraIntrinsics,
    near: float,
    far: float,
    renderer: Literal["tiny", "opengl"] = "tiny",
) -> list[float]:
    """PyBullet/OpenGL projection matrix (column-major, 16 floats) realising (3.2).

    An image rendered by ``p.getCameraImage(width, height, view, proj)`` with this
    matrix has exactly the intrinsics fx, fy, cx, cy (principal point offset included)
    in the OpenCV pixel convention of this module: row 0 of the returned image is the
    top, v grows downward. ``near`` and ``far`` [m] are the clipping distances.

    The half-pixel bookkeeping depends on where the rasteriser samples a pixel:

    * ``"tiny"`` (``p.ER_TINY_RENDERER``, the only renderer in ``p.DIRECT``): it samples
      pixel i at screen x = i (not i + 0.5) and PyBullet flips the rows on readback
      (row j = H - 1 - screen row). Hence ``u = W (x_ndc + 1) / 2`` and
      ``v = H (1 - y_ndc) / 2 - 1``. Verified with PyBullet 3.2.7 in
      ``tests/test_camera.py``.
    * ``"opengl"`` (hardware OpenGL, GUI mode): the standard pixel-centre convention
      ``u = W (x_ndc + 1) / 2 - 1/2``, ``v = H (1 - y_ndc) / 2 - 1/2``. Not tested here
      (no GL context in DIRECT mode).
    """
    if not 0.0 < near < far:
        raise ModelError(f"need 0 < near < far, got near={near}, far={far}")
    W, H = float(intrinsics.width), float(intrinsics.height)
    if renderer == "tiny":
        off_u, off_v = 0.0, 1.0
    elif renderer == "opengl":
        off_u, off_v = 0.5, 0.5
    else:
        raise ModelError(f"renderer must be 'tiny' or 'opengl', got {renderer!r}")
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * intrinsics.fx / W
    P[0, 2] = 1.0 - 2.0 * (intrinsics.cx + off_u) / W
    P[1, 1] = 2.0 * intrinsics.fy / H
    P[1, 2] = 2.0 * (intrinsics.cy + off_v) / H - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return [float(v) for v in P.flatten(order="F")]


def pybullet_view_matrix(transform_camera_to_world_opencv: ArrayLike) -> list[float]:
    """PyBullet view matrix (world -> OpenGL camera, column-major, 16 floats).

    ``transform_camera_to_world_opencv`` is the camera pose H_0^c in the world with
    OpenCV camera axes (x right, y down, z forward). The OpenGL camera frame has the
    same origin and axes diag(1, -1, -1), so the view matrix is
    ``V = [[S R^T, -S R^T d], [0, 1]]`` with S = diag(1, -1, -1), cf. (2.3).
    """
    H = np.asarray(transform_camera_to_world_opencv, dtype=float)
    if H.shape != (4, 4):
        raise ModelError(f"expected a 4x4 camera pose, got shape {H.shape}")
    R, d = H[:3, :3], H[:3, 3]
    V = np.eye(4)
    V[:3, :3] = TRANSFORM_OPENCV_TO_OPENGL @ R.T
    V[:3, 3] = -V[:3, :3] @ d
    return [float(v) for v in V.flatten(order="F")]


def depth_from_zbuffer(zbuffer: ArrayLike, near: float, far: float) -> FloatArray:
    """Metric depth z [m] (OpenCV camera z) from PyBullet's depth buffer in [0, 1].

    Inverts the perspective depth mapping of :func:`opengl_projection_matrix`:
    z = far near / (far - (far - near) b).
    """
    b = np.asarray(zbuffer, dtype=float)
    return far * near / (far - (far - near) * b)


def pose_std(points_object: np.ndarray, transform_object_to_camera: np.ndarray,
             camera_matrix: np.ndarray, noise_px: float) -> tuple[float, float]:
    """First-order 1-sigma [m], [rad] of the PnP pose (3.6) for i.i.d. corner noise
    ``noise_px`` [px].

    Cov = noise^2 (J^T J)^-1 with J the Jacobian of the projections (3.1)-(3.5) with
    respect to (rotation vector, translation); returns the square roots of the largest
    eigenvalues of its translation and rotation blocks (inf if J is rank deficient).
    """
    H = np.asarray(transform_object_to_camera, dtype=float)
    rvec = cv2.Rodrigues(H[:3, :3])[0]
    _, jac = cv2.projectPoints(np.ascontiguousarray(points_object, dtype=np.float64), rvec,
                               H[:3, 3].reshape(3, 1).copy(), camera_matrix, np.zeros(0))
    J = jac[:, :6]
    try:
        cov = noise_px**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return float("inf"), float("inf")
    std_r = float(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0)))
    std_t = float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:]).max(), 0.0)))
    return std_t, std_r
