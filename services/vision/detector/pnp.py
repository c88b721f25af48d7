"""PnP (3.6) on the marker corners: EPnP, IPPE and SQPnP, each refined by Levenberg-Marquardt.

All map markers lie in one plane, where EPnP alone is fragile (docs/vision.md), so the
planar IPPE solutions (both branches of the planar ambiguity) and SQPnP are candidates
too. Also the reprojection error (3.1)-(3.5); the first-order pose covariance
(``pose_std``) lives in ``models.camera``, where the planner's view choice uses it too.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from models.camera import pose_std, project_points  # pose_std: shared with the planner
from models.params import CameraIntrinsics

__all__ = ["PnPCandidate", "pose_std", "reprojection_rms", "solve_pnp_candidates"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PnPCandidate:
    """One refined PnP solution: H_c^o, RMS reprojection error [px], solver name."""

    method: str
    transform_object_to_camera: FloatArray
    rms_px: float
    valid: bool  # in front of the camera and marker face towards it


def _transform(rvec: np.ndarray, tvec: np.ndarray) -> FloatArray:
    """4x4 H_c^o from an OpenCV rotation vector and translation [m]."""
    H = np.eye(4)
    H[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))[0]
    H[:3, 3] = np.asarray(tvec, dtype=float).ravel()
    return H


def reprojection_rms(
    points_object: np.ndarray, points_px: np.ndarray,
    transform_object_to_camera: np.ndarray, camera_matrix: np.ndarray,
) -> float:
    """RMS [px] of the pinhole reprojection (3.1)-(3.5) residuals; inf if a point is behind.

    ``points_object`` (N, 3) [m], ``points_px`` (N, 2) [px], ``camera_matrix`` K (3.4).
    """
    K = camera_matrix
    intrinsics = CameraIntrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
    uv = project_points(points_object, transform_object_to_camera, intrinsics)
    if np.any(np.isnan(uv)):  # a point on or behind the camera plane
        return float("inf")
    return float(np.sqrt(np.mean(np.sum((uv - points_px) ** 2, axis=1))))


def _faces_camera(H: np.ndarray, points_object: np.ndarray,
                  normal_object: np.ndarray) -> bool:
    """All points in front of the camera and the marker face (normal) towards it."""
    pc = points_object @ H[:3, :3].T + H[:3, 3]
    if np.any(pc[:, 2] <= 0):
        return False
    normal_c = H[:3, :3] @ normal_object
    # the vector from a point to the camera origin is -pc; the face is seen from the front
    # when the normal has a positive component along it
    return bool(np.all(-pc @ normal_c > 0))


def solve_pnp_candidates(
    points_object: np.ndarray, points_px: np.ndarray, camera_matrix: np.ndarray,
    normal_object: np.ndarray | None = None,
) -> list[PnPCandidate]:
    """EPnP (3.6), both IPPE solutions and SQPnP, each refined by Levenberg-Marquardt.

    ``points_object`` (N, 3) [m] must be coplanar for IPPE (else IPPE is skipped);
    ``points_px`` (N, 2) [px]; no distortion (Table A.4 gives none). ``normal_object``
    is the side of the plane the markers are printed on (default: the plane normal
    pointing to the camera, i.e. no face check). Candidates are returned unsorted.
    """
    obj = np.ascontiguousarray(points_object, dtype=np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(points_px, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(camera_matrix, dtype=np.float64)
    dist = np.zeros(0)
    seeds: list[tuple[str, np.ndarray, np.ndarray]] = []
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_EPNP)
    if ok:
        seeds.append(("epnp", rvec, tvec))
    try:
        n_sol, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
        for i in range(n_sol):
            seeds.append((f"ippe{i}", rvecs[i], tvecs[i]))
    except cv2.error:
        pass  # not coplanar: IPPE does not apply
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            seeds.append(("sqpnp", rvec, tvec))
    except cv2.error:
        pass
    out: list[PnPCandidate] = []
    for method, rvec, tvec in seeds:
        r = np.asarray(rvec, dtype=np.float64).reshape(3, 1).copy()
        t = np.asarray(tvec, dtype=np.float64).reshape(3, 1).copy()
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))):
            continue
        r, t = cv2.solvePnPRefineLM(obj, img, K, dist, r, t)
        H = _transform(r, t)
        rms = reprojection_rms(obj, img, H, K)
        valid = np.isfinite(rms) and (
            normal_object is None or _faces_camera(H, obj, normal_object))
        out.append(PnPCandidate(method, H, rms, bool(valid)))
    return out


