"""The object pose H_c^o from the ArUco markers of one image (Sec. 3.1, (3.1)-(3.6)).

:class:`MarkerPoseEstimator` returns the pose of the object in the OpenCV camera frame
(x right, y down, z forward), or an explicit ``no_detection`` with the reason. No bus,
no clock: ``services.vision.node`` feeds it. Pipeline: gray image once
(:func:`~.markers.to_gray`), marker corners (:class:`~.markers.MarkerDetector`), PnP
over all corners of all visible markers (:mod:`.pnp`), acceptance (:mod:`.acceptance`).

Lens distortion: with ``distortion`` coefficients (k1, k2, p1, p2, k3) of OpenCV's
Brown-Conrady model (a calibration result, :mod:`models.realism.camera`), the detected
corners are undistorted onto the pinhole image of the same K before PnP, so (3.1)-(3.6)
and the acceptance tests hold as for an ideal pinhole camera. The result's
``corners_px`` stay the detected (distorted) ones, as seen in the image.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from models import grasp_object
from models.params import CAMERA, CameraIntrinsics
from services.vision.detector.acceptance import PoseResult, pose_from_markers
from services.vision.detector.config import DetectorConfig
from services.vision.detector.markers import Box, MarkerDetector, to_gray
from services.vision.errors import VisionError

__all__ = ["MarkerPoseEstimator"]

FloatArray = NDArray[np.float64]


class MarkerPoseEstimator:
    """H_c^o from the ArUco markers of one image, (3.1)-(3.6) with the acceptance tests.

    ``marker_corners_object`` maps marker id -> (4, 3) corners [m] in the object frame in
    OpenCV corner order (default: the grasp object's, ``models.grasp_object``);
    ``marker_normal_object`` is the unit normal of the printed side (default +y_o).
    """

    def __init__(
        self,
        marker_corners_object: dict[int, np.ndarray] | None = None,
        intrinsics: CameraIntrinsics = CAMERA,
        config: DetectorConfig | None = None,
        marker_normal_object: np.ndarray | None = None,
    ) -> None:
        corners = (grasp_object.marker_corners_object() if marker_corners_object is None
                   else marker_corners_object)
        if not corners:
            raise VisionError("the marker map is empty")
        self.marker_corners_object: dict[int, FloatArray] = {}
        for mid, c in corners.items():
            arr = np.asarray(c, dtype=float)
            if arr.shape != (4, 3):
                raise VisionError(f"marker {mid}: corners must be (4, 3), got {arr.shape}")
            self.marker_corners_object[int(mid)] = arr
        self.intrinsics = intrinsics
        self.config = config or DetectorConfig()
        self.marker_normal_object = (np.array([0.0, 1.0, 0.0]) if marker_normal_object is None
                                     else np.asarray(marker_normal_object, dtype=float))
        self._markers = MarkerDetector(self.marker_corners_object, self.marker_normal_object,
                                       self.config)

    @property
    def last_roi(self) -> list[Box] | None:
        """Pixel boxes (x0, y0, x1, y1) of the last :meth:`detect`; None: whole image."""
        return self._markers.last_roi

    def detect(self, gray: np.ndarray) -> dict[int, FloatArray]:
        """Refined corners [px] (4, 2) of each map marker seen exactly once in ``gray``."""
        return self._markers.detect(gray)

    def estimate(self, image_bgr: np.ndarray, intrinsics: CameraIntrinsics | None = None,
                 distortion: np.ndarray | None = None) -> PoseResult:
        """Pose of the object in the camera from a BGR (or gray) uint8 image.

        ``intrinsics`` overrides the constructor's (e.g. those of an image header);
        ``distortion`` (k1, k2, p1, p2, k3): the lens' (None or zeros: a pinhole).
        Never raises for image content; a non-image raises :class:`VisionError`.
        """
        return self.estimate_gray(to_gray(image_bgr), intrinsics, distortion)

    def estimate_gray(self, gray: np.ndarray, intrinsics: CameraIntrinsics | None = None,
                      distortion: np.ndarray | None = None) -> PoseResult:
        """As :meth:`estimate` for an (H, W) uint8 gray image."""
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise VisionError(f"gray image must be (H, W) uint8, got {gray.shape} {gray.dtype}")
        detected = self._markers.detect(gray)
        return self.estimate_from_corners(detected, intrinsics, distortion)

    def estimate_from_corners(self, corners_px: dict[int, np.ndarray],
                              intrinsics: CameraIntrinsics | None = None,
                              distortion: np.ndarray | None = None) -> PoseResult:
        """PnP (3.6) over all corners of the given markers, with the acceptance tests.

        ``corners_px`` maps marker id -> (4, 2) corners [px] as detected; ids not in the
        map are ignored. With ``distortion`` they are undistorted first (module
        docstring). An outlier marker is left out (:func:`~.acceptance.pose_from_markers`).
        """
        K = (intrinsics or self.intrinsics).matrix()
        ids = sorted(m for m in corners_px if m in self.marker_corners_object)
        corners = {m: np.asarray(corners_px[m], dtype=float).reshape(4, 2) for m in ids}
        if not ids:
            return PoseResult("no_detection", reason="no_markers")
        if distortion is None or not np.any(distortion):
            return pose_from_markers(corners, self.marker_corners_object,
                                     self.marker_normal_object, K, self.config)
        pinhole = {m: undistort_px(c, K, distortion) for m, c in corners.items()}
        result = pose_from_markers(pinhole, self.marker_corners_object,
                                   self.marker_normal_object, K, self.config)
        result.corners_px = corners
        return result


def undistort_px(points_px: np.ndarray, camera_matrix: np.ndarray,
                 distortion: np.ndarray) -> FloatArray:
    """(N, 2) pixels of a distorted image -> where the pinhole camera of the same K
    (3.4) would see them (OpenCV's iterative inverse, run to 1e-10 convergence)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    pts = np.ascontiguousarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
    K = np.asarray(camera_matrix, dtype=np.float64)
    dist = np.asarray(distortion, dtype=np.float64).reshape(-1)
    return cv2.undistortPoints(pts, K, dist, None, None, K, crit).reshape(-1, 2)
