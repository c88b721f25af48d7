"""The object pose H_c^o from the ArUco markers of one image (Sec. 3.1, (3.1)-(3.6)).

:class:`MarkerPoseEstimator` returns the pose of the object in the OpenCV camera frame
(x right, y down, z forward), or an explicit ``no_detection`` with the reason. No bus,
no clock: ``services.vision.node`` feeds it. Pipeline: gray image once
(:func:`~.markers.to_gray`), marker corners (:class:`~.markers.MarkerDetector`), PnP
over all corners of all visible markers (:mod:`.pnp`), acceptance (:mod:`.acceptance`).
"""

from __future__ import annotations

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

    def estimate(self, image_bgr: np.ndarray,
                 intrinsics: CameraIntrinsics | None = None) -> PoseResult:
        """Pose of the object in the camera from a BGR (or gray) uint8 image.

        ``intrinsics`` overrides the constructor's (e.g. those of an image header).
        Never raises for image content; a non-image raises :class:`VisionError`.
        """
        return self.estimate_gray(to_gray(image_bgr), intrinsics)

    def estimate_gray(self, gray: np.ndarray,
                      intrinsics: CameraIntrinsics | None = None) -> PoseResult:
        """As :meth:`estimate` for an (H, W) uint8 gray image."""
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise VisionError(f"gray image must be (H, W) uint8, got {gray.shape} {gray.dtype}")
        detected = self._markers.detect(gray)
        return self.estimate_from_corners(detected, intrinsics)

    def estimate_from_corners(self, corners_px: dict[int, np.ndarray],
                              intrinsics: CameraIntrinsics | None = None) -> PoseResult:
        """PnP (3.6) over all corners of the given markers, with the acceptance tests.

        ``corners_px`` maps marker id -> (4, 2) corners [px]; ids not in the map are
        ignored. An outlier marker is left out (:func:`~.acceptance.pose_from_markers`).
        """
        K = (intrinsics or self.intrinsics).matrix()
        ids = sorted(m for m in corners_px if m in self.marker_corners_object)
        corners = {m: np.asarray(corners_px[m], dtype=float).reshape(4, 2) for m in ids}
        if not ids:
            return PoseResult("no_detection", reason="no_markers")
        return pose_from_markers(corners, self.marker_corners_object,
                                 self.marker_normal_object, K, self.config)
