"""Object pose from the ArUco markers in one image (Sec. 3.1, (3.1)-(3.6)): the pure core.

``MarkerPoseEstimator.estimate(image)`` returns the pose H_c^o = [R_c^o | t_c^o] of the
object in the OpenCV camera frame (x right, y down, z forward), or an explicit
``no_detection`` with the reason. No bus, no clock: ``services.vision.node`` feeds it.

Pipeline, and why:

1. **Gray once.** The detector works on one 8-bit gray image; a colour image is converted
   exactly once (:func:`to_gray`), the node hands the gray image in directly.
2. **Detection** with ``cv2.aruco.ArucoDetector`` (``DICT_4X4_50``) and sub-pixel corner
   refinement, in two stages (see "Detection speed" below): the markers are *located*
   on the gray image downscaled by 2, then *detected again at full resolution* in
   small boxes around them, and the corners are refined on the full image
   (``cv2.cornerSubPix`` with OpenCV's own window rule for ``CORNER_REFINE_SUBPIX``).
   Ids not in the marker map are ignored; an id seen twice is dropped altogether (at
   most one copy can be the object's, and we cannot tell which).
3. **All corners of all visible markers** go into one PnP problem (3.6): n = 4 x markers
   point pairs, the thesis' choice (one marker alone is badly conditioned in depth and
   tilt).
4. **Candidates.** The thesis solved (3.6) with EPnP. All our markers lie in *one plane*
   (the base's top face), and for coplanar points EPnP is fragile: on the four corners
   of one marker it lands on the wrong branch a third of the time
   (docs: MEASURED.md). We therefore solve with EPnP *and* with IPPE (the analytic
   planar solver, which returns *both* solutions of the planar ambiguity, i.e. the
   true pose and its mirror about the viewing ray), and SQPnP (globally optimal for any
   point layout). Every candidate is refined by Levenberg-Marquardt on the
   reprojection error (``cv2.solvePnPRefineLM``).
5. **Physical checks** drop a candidate whose points lie behind the camera (z <= 0) or
   whose marker face points away from the camera (a printed marker is only decodable
   from its front side, so the true pose always shows its front).
6. **Choice.** The candidate with the lowest RMS reprojection error wins.
7. **Rejection** (explicit ``no_detection``, never a stale or a guessed pose):

   * fewer than ``min_points`` point pairs (4 = one marker);
   * best RMS error above ``max_rms_px``;
   * *ambiguity*: another valid candidate that is a distinct pose (rotation differs
     by more than ``distinct_angle`` or translation by more than ``distinct_distance``)
     explains the corners almost as well (RMS within ``ambiguity_margin_px`` of the
     best). Then the corners cannot tell the two poses apart at the image noise level,
     and picking one would be a coin toss. With the three spread markers this never
     fires on our renders; with a single far marker it does, so a lone marker yields a
     correct pose when its perspective decides the flip and a rejection when it does
     not (tests/test_vision.py measures both).

Two more guards, measured on approach renders (``bench/vision.py``):

* **Outlier marker.** A fingertip that covers part of a marker's white quiet zone merges
  its black border with the (black) finger: the marker still decodes, but its corners
  move by several pixels. A set whose total RMS exceeds ``max_rms_px`` or in which one
  marker's RMS exceeds ``max_marker_rms_px`` is rejected; the sets with one marker left
  out are then tried and the best accepted one is used (``rejected_ids``).
* **Conditioning.** The first-order covariance noise^2 (J^T J)^-1 of the pose for a
  corner noise of ``corner_noise_px`` (0.4 px, the residual level of our renders;
  :func:`pose_std`) predicts the error well (measured errors are mostly within 1-3
  sigma). A single-marker pose whose predicted 1-sigma exceeds ``max_translation_std``
  (3 mm) or ``max_rotation_std`` (2 deg), or a multi-marker pose beyond 5 mm / 3 deg
  (``*_multi``), is rejected as ``ill_conditioned``; both limits grow with 1/fx for a
  scaled camera (``std_reference_fx``). This is what decides
  the single-marker case: one 40 mm marker gives 2-3 mm sigma within ~0.45 m (accepted,
  errors of 1-5 mm) but 4-15 mm sigma beyond (rejected; the errors there reach 10-27 mm
  and 10 deg, which would mislead the filter).

Detector parameters (``DetectorConfig``), chosen for 1024^2 frames of markers that are
at least ~40 px wide (40 mm at <= 1.1 m, f = 1123 px): at full resolution,
adaptive-threshold windows of 7 and 19 px (OpenCV's default runs three passes, 3, 13 and
23 px; the 3 px window only finds noise-sized blobs at this resolution and a third pass
found no extra marker on our renders, while detection time fell from ~5.4 ms to ~2.4 ms
median on 60 approach frames), ``minMarkerPerimeterRate`` 0.05 (perimeter >= 51 px,
sides >= ~13 px: drops small contour candidates early, still far below the smallest
real marker), sub-pixel refinement in a 5 px half window to 0.01 px.

Detection speed. Full-resolution detection of a 1024^2 frame cost 2.3-5 ms median (more
than half of the image-to-pose path) and ~10 ms with both cores busy; the cost grows
faster than the pixel count (0.39 ms for 512^2, 3.9 ms for 1024^2 on the same content).
Hence:

* **Locate** on the half-size image (``cv2.resize``, ``INTER_AREA``, i.e. a 2x2 box mean;
  ``detection_scale``) with one adaptive-threshold window of 5 px (10 full-size px).
  The perimeter rate is relative to the image side, so it keeps its physical meaning.
* **Boxes.** The map markers are coplanar, so the corners found (scaled up,
  ``x_full = 2 x_half + 1/2`` with pixel centres at integers) give a plane-to-image
  homography; every map marker is projected through it (also those not found at half
  size) and gets a box of its projected corners plus ``roi_margin_px`` + ``roi_margin_rel``
  times its side (quiet zone, threshold windows, extrapolation error); overlapping boxes
  are merged (:meth:`MarkerPoseEstimator._roi`). They cover a median 11 % (max 31 %) of
  the image on the approach frames.
* **Detect** in each box at full resolution with the full-resolution parameters above
  (the perimeter rates rescaled to the box side) and **refine** on the full image with
  ``cv2.cornerSubPix``, half window ``min(corner_refine_win, max(1, round(0.3 * module
  size)))``: OpenCV's rule, which reproduces its own refinement to the last bit.

The result equals full-resolution detection: on 67 approach frames (60 of
``bench/vision.py`` and the 7 near frames of tests/test_vision.py) every refined corner
is bit-identical, and so is every pose. (Refining the half-size corners directly at full
resolution, without the second detection, is not: where a finger touches a marker's
quiet zone the half-size quad's corner lies 5-6 px off, outside the refinement
window, and one near frame lost its pose.) Detection time fell from 5.2 to 2.5 ms
median and the whole node path from 6.0 to 3.7 ms (interleaved on the same frames, one
core busy with other work). Fallbacks to the whole full-resolution image: images whose
downscaled smaller side would be below ``min_downscaled_side`` (e.g. 512^2), frames in
which the half-size image shows no map marker (``full_resolution_fallback``; costs one
full detection on frames without the object), and a homography whose plane horizon
crosses the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from models import grasp_object
from models.params import CAMERA, CameraIntrinsics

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

FloatArray = NDArray[np.float64]
Box = tuple[int, int, int, int]  # [px] x0, y0, x1, y1 (exclusive)


class VisionError(Exception):
    """Base of every error raised by :mod:`services.vision`."""


@dataclass(frozen=True)
class DetectorConfig:
    """ArUco detection and PnP acceptance settings (see the module docstring)."""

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
    # with two or more markers the pose cannot flip (no planar ambiguity of a single
    # square); the limits are looser so that the start poses (6.1a/b) at ~0.8 m, where
    # two markers give 2-3.5 mm sigma, yield an estimate (errors measured 0.3-3.3 mm)
    max_translation_std_multi: float = 0.005  # [m]
    max_rotation_std_multi: float = float(np.deg2rad(3.0))  # [rad]
    #: the two limits above hold for a camera of this focal length [px] (Table A.4); a
    #: scaled camera (fewer pixels per radian) gets them scaled by fx_reference / fx, so
    #: that it accepts poses at the same distances as the full-resolution camera
    std_reference_fx: float = 1122.98
    ambiguity_margin_px: float = 0.5  # [px] see "ambiguity" in the module docstring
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
    runner_up_rms_px: float | None = None  # [px] best distinct alternative, if any
    translation_std: float | None = None  # [m] predicted 1-sigma of t_c^o (largest axis)
    rotation_std: float | None = None  # [rad] predicted 1-sigma of R_c^o (largest axis)
    rejected_ids: list[int] = field(default_factory=list)  # detected, left out as outliers

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass(frozen=True)
class PnPCandidate:
    """One refined PnP solution: H_c^o, RMS reprojection error [px], solver name."""

    method: str
    transform_object_to_camera: FloatArray
    rms_px: float
    valid: bool  # in front of the camera and marker face towards it


def to_gray(image: np.ndarray, encoding: str = "bgr8") -> np.ndarray:
    """8-bit gray image from an (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) uint8 array.

    ``encoding`` (``bgr8``, ``rgb8``, ``bgra8``, ``rgba8``, ``mono8``) gives the channel
    order. Raises :class:`VisionError` for anything else.
    """
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise VisionError("image must be a uint8 numpy array")
    if image.ndim == 2:
        return image
    if image.ndim != 3:
        raise VisionError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
    channels = image.shape[2]
    codes = {
        ("bgr8", 3): cv2.COLOR_BGR2GRAY, ("rgb8", 3): cv2.COLOR_RGB2GRAY,
        ("bgra8", 4): cv2.COLOR_BGRA2GRAY, ("rgba8", 4): cv2.COLOR_RGBA2GRAY,
    }
    if channels == 1:
        return image[:, :, 0]
    code = codes.get((encoding, channels))
    if code is None:
        raise VisionError(f"cannot convert encoding {encoding!r} with {channels} channels")
    return cv2.cvtColor(image, code)


def _transform(rvec: np.ndarray, tvec: np.ndarray) -> FloatArray:
    H = np.eye(4)
    H[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))[0]
    H[:3, 3] = np.asarray(tvec, dtype=float).ravel()
    return H


def reprojection_rms(
    points_object: np.ndarray, points_px: np.ndarray,
    transform_object_to_camera: np.ndarray, camera_matrix: np.ndarray,
) -> float:
    """RMS [px] of the pinhole reprojection (3.1)-(3.5) residuals; inf if a point is behind."""
    H = transform_object_to_camera
    pc = points_object @ H[:3, :3].T + H[:3, 3]
    if np.any(pc[:, 2] <= 0):
        return float("inf")
    uv = pc[:, :2] / pc[:, 2:3] * np.diag(camera_matrix)[:2] + camera_matrix[:2, 2]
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


def pose_std(points_object: np.ndarray, transform_object_to_camera: np.ndarray,
             camera_matrix: np.ndarray, noise_px: float) -> tuple[float, float]:
    """First-order 1-sigma [m], [rad] of the PnP pose for i.i.d. corner noise ``noise_px``.

    Cov = noise^2 (J^T J)^-1 with J the Jacobian of the projections (3.1)-(3.5) with
    respect to (rotation vector, translation); returns the square roots of the largest
    eigenvalues of its translation and rotation blocks (inf if J is rank deficient).
    """
    H = transform_object_to_camera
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


def _angle_between(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle [rad] of Ra^T Rb, ``atan2(|vee(skew)|, (trace - 1) / 2)``: accurate everywhere.

    Equals :func:`models.rotations.rotation_angle_between` (which goes through a
    quaternion and costs ~0.15 ms a call, three calls per marker set).
    """
    R = Ra.T @ Rb
    s = 0.5 * math.hypot(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    return math.atan2(s, c)


def _distinct(a: np.ndarray, b: np.ndarray, angle: float, distance: float) -> bool:
    return (_angle_between(a[:3, :3], b[:3, :3]) > angle
            or float(np.linalg.norm(a[:3, 3] - b[:3, 3])) > distance)


class MarkerPoseEstimator:
    """H_c^o from the ArUco markers of one image, (3.1)-(3.6) plus the guards above.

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
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco,
                                                               self.config.dictionary))
        self._dictionary = dictionary
        self._detector = cv2.aruco.ArucoDetector(
            dictionary, self.config.detector_parameters(refine=False))
        self._scaled_detector = cv2.aruco.ArucoDetector(
            dictionary, self.config.detector_parameters(scaled=True, refine=False))
        # modules along a marker side: data bits plus the black border on both sides
        self._modules = (dictionary.markerSize
                         + 2 * self._detector.getDetectorParameters().markerBorderBits)
        self._criteria = self.config.refine_criteria()
        self._roi_params = self.config.detector_parameters(refine=False)
        self._max_perimeter_rate = float(self._roi_params.maxMarkerPerimeterRate)
        self._roi_detector = cv2.aruco.ArucoDetector(dictionary, self._roi_params)
        self._plane_xy, self._plane_all = self._plane_coordinates()
        #: pixel boxes (x0, y0, x1, y1) of the last :meth:`detect`, None: whole image
        self.last_roi: list[Box] | None = None

    def _plane_coordinates(self) -> tuple[dict[int, FloatArray] | None, FloatArray]:
        """2-D coordinates [m] of the map corners in their common plane (None: not planar).

        Returns (id -> (4, 2), all corners as (N, 3) homogeneous [x, y, 1]).
        """
        pts = np.concatenate(list(self.marker_corners_object.values()))
        n = self.marker_normal_object / np.linalg.norm(self.marker_normal_object)
        if np.abs((pts - pts[0]) @ n).max() > 1e-6:
            return None, np.zeros((0, 3))
        e1 = pts[1] - pts[0] - ((pts[1] - pts[0]) @ n) * n
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        basis = np.column_stack((e1, e2))
        xy = {m: (c - pts[0]) @ basis for m, c in self.marker_corners_object.items()}
        all_xy = (pts - pts[0]) @ basis
        return xy, np.column_stack((all_xy, np.ones(len(all_xy))))

    def detect(self, gray: np.ndarray) -> dict[int, FloatArray]:
        """Refined corners [px] (4, 2) of each map marker seen exactly once in ``gray``.

        Finds the markers on the downscaled image (``detection_scale``), detects them
        again at full resolution in the region of interest they span (:meth:`_roi`), and
        refines the corners on ``gray``; the fallbacks of the module docstring detect
        on the whole full-resolution image instead. ``last_roi`` tells which was used.
        """
        cfg = self.config
        s = cfg.detection_scale
        h, w = gray.shape[:2]
        self.last_roi = None
        if s > 1 and min(h, w) // s >= cfg.min_downscaled_side:
            # crop to a multiple of s so that the box filter is exactly s x s
            hs, ws = h // s, w // s
            small = cv2.resize(gray[:hs * s, :ws * s], (ws, hs), interpolation=cv2.INTER_AREA)
            found = self._map_markers(self._scaled_detector, small)
            if not found and not cfg.full_resolution_fallback:
                return {}
            # pixel centres at integers: small pixel i covers s*i .. s*i + s - 1
            boxes = self._roi({m: s * c + 0.5 * (s - 1) for m, c in found.items()}, h, w)
            if boxes:
                params = self._roi_params
                raw: list[tuple[int, FloatArray]] = []
                for x0, y0, x1, y1 in boxes:
                    # OpenCV takes the perimeter limits relative to the larger image side
                    scale = max(h, w) / max(x1 - x0, y1 - y0)
                    params.minMarkerPerimeterRate = cfg.min_marker_perimeter_rate * scale
                    params.maxMarkerPerimeterRate = self._max_perimeter_rate * scale
                    self._roi_detector.setDetectorParameters(params)
                    offset = np.array([x0, y0], dtype=np.float32)
                    raw += [(m, c + offset) for m, c in
                            self._raw_markers(self._roi_detector, gray[y0:y1, x0:x1])]
                in_roi = self._unique(raw)
                if in_roi or not cfg.full_resolution_fallback:
                    self.last_roi = boxes
                    return self._refine(gray, in_roi)
        return self._refine(gray, self._map_markers(self._detector, gray))

    def _roi(self, corners: dict[int, FloatArray], h: int, w: int) -> list[Box]:
        """Pixel boxes (x0, y0, x1, y1) around every map marker; empty: use the whole image.

        The map markers are coplanar (the base's top face), so the corners found give a
        plane-to-image homography (least squares over all of them); each map marker's
        corners are projected through it and its box is grown by ``roi_margin_px`` plus
        ``roi_margin_rel`` times its largest projected side, which covers the
        homography's extrapolation error, the white quiet zone and the
        adaptive-threshold windows. Overlapping boxes are merged, so that one marker is
        never seen in two boxes. Empty without corners, for a non-planar map, or when
        the plane's horizon is near (a projection with the wrong sign).
        """
        if not corners or self._plane_xy is None:
            return []
        ids = sorted(corners)
        src = np.concatenate([self._plane_xy[m] for m in ids])
        dst = np.concatenate([corners[m] for m in ids]).astype(np.float64)
        Hp, _ = cv2.findHomography(src, dst, 0)
        if Hp is None or not np.all(np.isfinite(Hp)):
            return []
        uvw = self._plane_all @ Hp.T
        if not (np.all(uvw[:, 2] > 0) or np.all(uvw[:, 2] < 0)):
            return []
        quads = (uvw[:, :2] / uvw[:, 2:3]).reshape(-1, 4, 2)
        sides = np.linalg.norm(quads - np.roll(quads, -1, axis=1), axis=2).max(axis=1)
        cfg = self.config
        boxes: list[list[float]] = []
        for quad, side in zip(quads, sides, strict=True):
            pad = cfg.roi_margin_px + cfg.roi_margin_rel * float(side)
            lo, hi = quad.min(axis=0) - pad, quad.max(axis=0) + pad
            boxes.append([max(lo[0], 0.0), max(lo[1], 0.0), min(hi[0] + 1, w), min(hi[1] + 1, h)])
        boxes = [b for b in boxes if b[2] - b[0] >= 16 and b[3] - b[1] >= 16]
        merged = True
        while merged:  # a handful of boxes: quadratic merging is fine
            merged = False
            for i in range(len(boxes)):
                for j in range(i + 1, len(boxes)):
                    a, b = boxes[i], boxes[j]
                    if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                        boxes[i] = [min(a[0], b[0]), min(a[1], b[1]),
                                    max(a[2], b[2]), max(a[3], b[3])]
                        del boxes[j]
                        merged = True
                        break
                if merged:
                    break
        return [(int(np.floor(b[0])), int(np.floor(b[1])), int(np.ceil(b[2])),
                 int(np.ceil(b[3]))) for b in boxes]

    def _raw_markers(self, detector: cv2.aruco.ArucoDetector,
                     gray: np.ndarray) -> list[tuple[int, FloatArray]]:
        """(id, unrefined corners [px of ``gray``] (4, 2)) of every map-id detection."""
        corners, ids, _ = detector.detectMarkers(gray)
        if ids is None or len(corners) == 0:
            return []
        return [(int(mid), np.asarray(c, dtype=np.float32).reshape(4, 2))
                for mid, c in zip(np.asarray(ids).ravel(), corners, strict=True)
                if int(mid) in self.marker_corners_object]

    @staticmethod
    def _unique(raw: list[tuple[int, FloatArray]]) -> dict[int, FloatArray]:
        """The detections whose id occurs exactly once."""
        flat = [m for m, _ in raw]
        return {m: c for m, c in raw if flat.count(m) == 1}

    def _map_markers(self, detector: cv2.aruco.ArucoDetector,
                     gray: np.ndarray) -> dict[int, FloatArray]:
        """Unrefined corners [px of ``gray``] of each map marker seen exactly once."""
        return self._unique(self._raw_markers(detector, gray))

    def _refine(self, gray: np.ndarray, corners: dict[int, FloatArray],
                reach: int = 1) -> dict[int, FloatArray]:
        """``cv2.cornerSubPix`` on ``gray``, OpenCV's ``CORNER_REFINE_SUBPIX`` window rule.

        Half window per marker: ``min(corner_refine_win, max(1, round(rel * module)))``
        with the module size = mean side length / modules per side (OpenCV's
        ``getAverageModuleSize``; ``round`` is half-to-even like ``cvRound``).
        """
        cfg = self.config
        out: dict[int, FloatArray] = {}
        for mid, c in corners.items():
            c = np.ascontiguousarray(c, dtype=np.float32).reshape(4, 1, 2)
            side = float(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=2).sum())
            module = side / (4 * self._modules)
            win = reach * min(cfg.corner_refine_win,
                              max(1, round(cfg.corner_refine_relative_win * module)))
            c = cv2.cornerSubPix(gray, c, (win, win), (-1, -1), self._criteria)
            out[mid] = c.reshape(4, 2).astype(np.float64)
        return out

    def _limits(self, camera_matrix: np.ndarray, n_markers: int) -> tuple[float, float]:
        """Conditioning limits [m], [rad] for this camera and number of markers."""
        cfg = self.config
        scale = max(1.0, cfg.std_reference_fx / float(camera_matrix[0, 0]))
        if n_markers == 1:
            return cfg.max_translation_std * scale, cfg.max_rotation_std * scale
        return cfg.max_translation_std_multi * scale, cfg.max_rotation_std_multi * scale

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
        detected = self.detect(gray)
        return self.estimate_from_corners(detected, intrinsics)

    def estimate_from_corners(self, corners_px: dict[int, np.ndarray],
                              intrinsics: CameraIntrinsics | None = None) -> PoseResult:
        """PnP (3.6) over all corners of the given markers, with the guards above.

        The full marker set is tried first; if it is rejected for its reprojection
        error and has several markers, every set with one marker left out is tried (a
        fingertip over a marker's quiet zone shifts its corners while it still decodes), and
        the accepted one with the lowest RMS error wins. ``rejected_ids`` names the
        marker left out.
        """
        K = (intrinsics or self.intrinsics).matrix()
        ids = sorted(m for m in corners_px if m in self.marker_corners_object)
        corners = {m: np.asarray(corners_px[m], dtype=float).reshape(4, 2) for m in ids}
        if not ids:
            return PoseResult("no_detection", reason="no_markers")
        full = self._solve_set(ids, corners, K)
        if full.ok or len(ids) < 2 or full.reason != "reprojection_error":
            full.corners_px = corners
            return full
        subsets = [self._solve_set([m for m in ids if m != out], corners, K) for out in ids]
        accepted = [r for r in subsets if r.ok]
        if not accepted:
            full.corners_px = corners
            return full
        best = min(accepted, key=lambda r: r.reprojection_rms_px)
        best.corners_px = corners
        best.rejected_ids = [m for m in ids if m not in best.marker_ids]
        return best

    def _solve_set(self, ids: list[int], corners: dict[int, FloatArray],
                   K: np.ndarray) -> PoseResult:
        """PnP on one marker set and the acceptance tests of the module docstring."""
        cfg = self.config
        n = 4 * len(ids)
        out = PoseResult("no_detection", marker_ids=list(ids), n_points=n)
        if n < cfg.min_points:
            out.reason = "too_few_points"
            return out
        obj = np.concatenate([self.marker_corners_object[m] for m in ids])
        img = np.concatenate([corners[m] for m in ids])
        candidates = [c for c in solve_pnp_candidates(obj, img, K, self.marker_normal_object)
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
        out.runner_up_rms_px = rivals[0].rms_px if rivals else None
        marker_rms = [reprojection_rms(self.marker_corners_object[m], corners[m], H, K)
                      for m in ids]
        out.translation_std, out.rotation_std = pose_std(obj, H, K, cfg.corner_noise_px)
        if best.rms_px > cfg.max_rms_px or max(marker_rms) > cfg.max_marker_rms_px:
            out.reason = "reprojection_error"
        elif rivals and rivals[0].rms_px - best.rms_px < cfg.ambiguity_margin_px:
            out.reason = "ambiguous"
        elif (out.translation_std > self._limits(K, len(ids))[0]
              or out.rotation_std > self._limits(K, len(ids))[1]):
            out.reason = "ill_conditioned"
        else:
            out.status = "ok"
            out.transform_object_to_camera = H
        return out
