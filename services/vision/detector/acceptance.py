"""Acceptance of a PnP pose (3.6): which candidate wins and when an image gives no pose.

For one marker set, all corners of all its markers go into one PnP problem
(:func:`~.pnp.solve_pnp_candidates`). Candidates behind the camera or showing the back
of the markers are dropped; the lowest RMS reprojection error wins. The set is rejected
(explicit ``no_detection``, never a stale or a guessed pose) for:

* ``too_few_points``: fewer than ``min_points`` point pairs (4 = one marker);
* ``no_valid_solution``: no candidate passed the physical checks;
* ``reprojection_error``: RMS over all corners above ``max_rms_px``, or one marker's
  RMS above ``max_marker_rms_px``;
* ``ambiguous``: a distinct valid candidate (rotation differs by more than
  ``distinct_angle`` or translation by more than ``distinct_distance``) explains the
  corners almost as well (RMS within ``ambiguity_margin_px``): the corners cannot tell
  the two poses apart at the image noise level;
* ``ill_conditioned``: the predicted 1-sigma of the pose (:func:`~.pnp.pose_std` for a
  corner noise ``corner_noise_px``) above ``max_translation_std`` / ``max_rotation_std``
  for one marker, ``*_multi`` for several; both grow with ``std_reference_fx / fx`` for
  a scaled camera.

An ``ambiguous`` or ``ill_conditioned`` set whose corners are explained keeps its
candidates as ``rough_candidates`` (issue 14): vision sends them as a ``"rough"``
measurement, a hint for the planner's view choice, never a pose for the filter.

**Outlier marker**: a full set rejected for its reprojection error is tried again with
each marker left out in turn, and the accepted one with the lowest RMS error wins
(``rejected_ids``). The measurements behind the limits: docs/vision.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from models.rotations import rotation_angle_between
from services.vision.detector.config import DetectorConfig
from services.vision.detector.pnp import pose_std, reprojection_rms, solve_pnp_candidates

__all__ = ["PoseResult", "conditioning_limits", "pose_from_markers", "solve_marker_set"]

FloatArray = NDArray[np.float64]


@dataclass
class PoseResult:
    """What one image gave.

    ``status`` is ``"ok"`` with ``transform_object_to_camera`` (4x4 H_c^o) or
    ``"no_detection"`` with ``transform_object_to_camera = None`` and ``reason`` one of
    ``"no_markers"``, ``"too_few_points"``, ``"no_valid_solution"``,
    ``"reprojection_error"``, ``"ambiguous"``, ``"ill_conditioned"``, ``"bad_image"``.
    ``marker_ids`` lists the markers the pose rests on (or, on a rejection, those that
    were tried); ``corners_px`` (id -> (4, 2) refined corners [px]) holds every detected
    map marker, for logging.
    """

    status: str
    transform_object_to_camera: FloatArray | None = None
    marker_ids: list[int] = field(default_factory=list)
    reprojection_rms_px: float | None = None  # [px] of the chosen pose
    n_points: int = 0
    corners_px: dict[int, FloatArray] = field(default_factory=dict)
    method: str = ""  # solver of the chosen candidate: "epnp", "ippe0", "ippe1", "sqpnp"
    reason: str = ""  # why there is no pose
    translation_std: float | None = None  # [m] predicted 1-sigma of t_c^o (largest axis)
    rotation_std: float | None = None  # [rad] predicted 1-sigma of R_c^o (largest axis)
    rejected_ids: list[int] = field(default_factory=list)  # detected, left out as outliers
    #: rejected as ``ambiguous`` or ``ill_conditioned`` with the corners well explained:
    #: H_c^o of the best candidate and of the distinct rivals within ``max_rms_px``, a
    #: rough pose for the planner's view choice (issue 14), never a measurement
    rough_candidates: list[FloatArray] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _distinct(a: np.ndarray, b: np.ndarray, angle: float, distance: float) -> bool:
    """Whether two poses H_c^o differ by more than ``angle`` [rad] or ``distance`` [m]."""
    return (rotation_angle_between(a[:3, :3], b[:3, :3]) > angle
            or float(np.linalg.norm(a[:3, 3] - b[:3, 3])) > distance)


def conditioning_limits(config: DetectorConfig, camera_matrix: np.ndarray,
                        n_markers: int) -> tuple[float, float]:
    """Largest accepted predicted 1-sigma [m], [rad] for this camera and marker count."""
    scale = max(1.0, config.std_reference_fx / float(camera_matrix[0, 0]))
    if n_markers == 1:
        return config.max_translation_std * scale, config.max_rotation_std * scale
    return config.max_translation_std_multi * scale, config.max_rotation_std_multi * scale


def solve_marker_set(ids: list[int], corners: dict[int, FloatArray],
                     marker_corners_object: dict[int, FloatArray],
                     marker_normal_object: np.ndarray, camera_matrix: np.ndarray,
                     config: DetectorConfig) -> PoseResult:
    """PnP (3.6) on the markers ``ids`` and the acceptance tests of the module docstring.

    ``corners`` maps id -> (4, 2) refined corners [px], ``marker_corners_object`` id ->
    (4, 3) corners [m] in the object frame, ``camera_matrix`` is K (3.4).
    """
    cfg = config
    K = camera_matrix
    n = 4 * len(ids)
    out = PoseResult("no_detection", marker_ids=list(ids), n_points=n)
    if n < cfg.min_points:
        out.reason = "too_few_points"
        return out
    obj = np.concatenate([marker_corners_object[m] for m in ids])
    img = np.concatenate([corners[m] for m in ids])
    candidates = [c for c in solve_pnp_candidates(obj, img, K, marker_normal_object)
                  if c.valid]
    if not candidates:
        out.reason = "no_valid_solution"
        return out
    candidates.sort(key=lambda c: c.rms_px)
    best = candidates[0]
    H = best.transform_object_to_camera
    rivals = [c for c in candidates[1:] if _distinct(
        c.transform_object_to_camera, H, cfg.distinct_angle, cfg.distinct_distance)]
    out.reprojection_rms_px = best.rms_px
    out.method = best.method
    marker_rms = [reprojection_rms(marker_corners_object[m], corners[m], H, K) for m in ids]
    out.translation_std, out.rotation_std = pose_std(obj, H, K, cfg.corner_noise_px)
    max_translation_std, max_rotation_std = conditioning_limits(cfg, K, len(ids))
    if best.rms_px > cfg.max_rms_px or max(marker_rms) > cfg.max_marker_rms_px:
        out.reason = "reprojection_error"
    elif rivals and rivals[0].rms_px - best.rms_px < cfg.ambiguity_margin_px:
        out.reason = "ambiguous"
    elif out.translation_std > max_translation_std or out.rotation_std > max_rotation_std:
        out.reason = "ill_conditioned"
    else:
        out.status = "ok"
        out.transform_object_to_camera = H
    if out.reason in ("ambiguous", "ill_conditioned"):
        out.rough_candidates = [H] + [c.transform_object_to_camera for c in rivals
                                      if c.rms_px <= cfg.max_rms_px][:3]
    return out


def pose_from_markers(corners: dict[int, FloatArray],
                      marker_corners_object: dict[int, FloatArray],
                      marker_normal_object: np.ndarray, camera_matrix: np.ndarray,
                      config: DetectorConfig) -> PoseResult:
    """The pose from all given map markers, or from all but an outlier marker.

    ``corners`` maps id -> (4, 2) corners [px] of map markers only (at least one). The
    full set is tried first; if it is rejected for its reprojection error and has
    several markers, every set with one marker left out is tried, and the accepted one
    with the lowest RMS error wins; ``rejected_ids`` names the marker left out.
    """
    ids = sorted(corners)

    def solve(subset: list[int]) -> PoseResult:
        return solve_marker_set(subset, corners, marker_corners_object,
                                marker_normal_object, camera_matrix, config)

    full = solve(ids)
    if full.ok or len(ids) < 2 or full.reason != "reprojection_error":
        full.corners_px = corners
        return full
    subsets = [solve([m for m in ids if m != out]) for out in ids]
    accepted = [r for r in subsets if r.ok]
    if not accepted:
        full.corners_px = corners
        return full
    best = min(accepted, key=lambda r: r.reprojection_rms_px)
    best.corners_px = corners
    best.rejected_ids = [m for m in ids if m not in best.marker_ids]
    return best
