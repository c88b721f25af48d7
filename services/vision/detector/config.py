"""Settings of the ArUco detection (Sec. 3.1) and of the acceptance of a PnP pose (3.6)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from models import grasp_object
from services.vision.errors import VisionError

__all__ = ["DetectorConfig"]


@dataclass(frozen=True)
class DetectorConfig:
    """ArUco detection and PnP acceptance settings (the figures behind them: docs/vision.md)."""

    dictionary: str = grasp_object.ARUCO_DICTIONARY
    adaptive_thresh_win_min: int = 7  # [px]
    adaptive_thresh_win_max: int = 19  # [px]
    adaptive_thresh_win_step: int = 12  # [px]: windows 7 and 19
    min_marker_perimeter_rate: float = 0.05  # [-] of the larger image side
    detection_scale: int = 2  # [-] detect on the gray image downscaled by this (1: full)
    scaled_thresh_win_min: int = 5  # [px of the downscaled image]
    scaled_thresh_win_max: int = 5  # [px of the downscaled image]: one pass, 10 full px
    scaled_thresh_win_step: int = 4  # [px]
    min_downscaled_side: int = 400  # [px] smaller images are detected at full resolution
    full_resolution_fallback: bool = True  # no map marker at the small scale: retry full
    roi_margin_px: float = 16.0  # [px] fixed margin of a full-resolution region
    roi_margin_rel: float = 0.35  # [-] margin per largest projected marker side [px]
    corner_refine_win: int = 5  # [px] half window of the sub-pixel refinement
    corner_refine_max_iter: int = 30
    corner_refine_min_accuracy: float = 0.01  # [px]
    #: refinement half window relative to the module size (OpenCV's
    #: ``relativeCornerRefinmentWinSize``), capped by ``corner_refine_win``
    corner_refine_relative_win: float = 0.3
    min_points: int = 4  # point pairs needed, (3.6) needs n >= 4
    max_rms_px: float = 1.5  # [px] worst accepted RMS reprojection error over all corners
    max_marker_rms_px: float = 2.0  # [px] worst accepted RMS of any one marker's corners
    corner_noise_px: float = 0.4  # [px] assumed corner noise (1 sigma) for the covariance
    max_translation_std: float = 0.003  # [m] worst accepted predicted 1-sigma of t_c^o
    max_rotation_std: float = float(np.deg2rad(2.0))  # [rad] same for the rotation
    # two or more markers cannot flip (no planar ambiguity of a single square): looser
    # limits, so that the start poses (6.1a/b) yield an estimate (docs/vision.md)
    max_translation_std_multi: float = 0.005  # [m]
    max_rotation_std_multi: float = float(np.deg2rad(3.0))  # [rad]
    #: the two limits above hold for a camera of this focal length [px] (Table A.4); a
    #: scaled camera (fewer pixels per radian) gets them scaled by fx_reference / fx, so
    #: that it accepts poses at the same distances as the full-resolution camera
    std_reference_fx: float = 1122.98
    ambiguity_margin_px: float = 0.5  # [px] see "ambiguity" in :mod:`.acceptance`
    distinct_angle: float = float(np.deg2rad(3.0))  # [rad]
    distinct_distance: float = 0.01  # [m]

    def __post_init__(self) -> None:
        if not hasattr(cv2.aruco, self.dictionary):
            raise VisionError(f"unknown ArUco dictionary {self.dictionary!r}")
        for prefix in ("adaptive", "scaled"):
            w_min = getattr(self, f"{prefix}_thresh_win_min")
            w_max = getattr(self, f"{prefix}_thresh_win_max")
            step = getattr(self, f"{prefix}_thresh_win_step")
            if not 3 <= w_min <= w_max or step < 1:
                raise VisionError(
                    f"need 3 <= {prefix}_thresh_win_min <= {prefix}_thresh_win_max and "
                    f"step >= 1, got {w_min}, {w_max}, {step}"
                )
        if self.detection_scale < 1:
            raise VisionError(f"detection_scale must be >= 1, got {self.detection_scale}")
        if self.min_points < 4:
            raise VisionError(f"PnP (3.6) needs min_points >= 4, got {self.min_points}")
        if self.max_rms_px <= 0 or self.ambiguity_margin_px < 0:
            raise VisionError("max_rms_px must be > 0 and ambiguity_margin_px >= 0")

    def detector_parameters(self, scaled: bool = False,
                            refine: bool = True) -> cv2.aruco.DetectorParameters:
        """The OpenCV parameter object for these settings.

        ``scaled``: the adaptive-threshold windows of the downscaled image; ``refine``:
        OpenCV's own sub-pixel refinement (off when :class:`MarkerPoseEstimator`
        refines on the full-resolution image itself).
        """
        prefix = "scaled" if scaled else "adaptive"
        p = cv2.aruco.DetectorParameters()
        p.adaptiveThreshWinSizeMin = getattr(self, f"{prefix}_thresh_win_min")
        p.adaptiveThreshWinSizeMax = getattr(self, f"{prefix}_thresh_win_max")
        p.adaptiveThreshWinSizeStep = getattr(self, f"{prefix}_thresh_win_step")
        p.minMarkerPerimeterRate = self.min_marker_perimeter_rate
        p.cornerRefinementMethod = (cv2.aruco.CORNER_REFINE_SUBPIX if refine
                                    else cv2.aruco.CORNER_REFINE_NONE)
        p.cornerRefinementWinSize = self.corner_refine_win
        p.cornerRefinementMaxIterations = self.corner_refine_max_iter
        p.cornerRefinementMinAccuracy = self.corner_refine_min_accuracy
        p.relativeCornerRefinmentWinSize = self.corner_refine_relative_win
        return p

    def refine_criteria(self) -> tuple[int, int, float]:
        """``cv2.cornerSubPix`` termination: iterations or step below the accuracy."""
        return (cv2.TERM_CRITERIA_MAX_ITER | cv2.TERM_CRITERIA_EPS,
                self.corner_refine_max_iter, self.corner_refine_min_accuracy)
