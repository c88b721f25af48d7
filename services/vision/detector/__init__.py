"""Object pose from the ArUco markers in one image (Sec. 3.1, (3.1)-(3.6)): the pure core.

One concept per module: :mod:`.config` (detection and acceptance settings),
:mod:`.markers` (ArUco detection, marker geometry, sub-pixel corners), :mod:`.pnp`
(EPnP, IPPE, SQPnP + Levenberg-Marquardt refinement, reprojection error, pose
covariance), :mod:`.acceptance` (the checks that accept or reject a pose),
:mod:`.pose` (:class:`MarkerPoseEstimator`, the pipeline). Design and measurements:
docs/vision.md.
"""

from services.vision.detector.acceptance import PoseResult
from services.vision.detector.config import DetectorConfig
from services.vision.detector.markers import to_gray
from services.vision.detector.pnp import (
    PnPCandidate,
    pose_std,
    reprojection_rms,
    solve_pnp_candidates,
)
from services.vision.detector.pose import MarkerPoseEstimator
from services.vision.errors import VisionError

__all__ = [
    "DetectorConfig",
    "MarkerPoseEstimator",
    "PnPCandidate",
    "PoseResult",
    "VisionError",
    "pose_std",
    "reprojection_rms",
    "solve_pnp_candidates",
    "to_gray",
]
