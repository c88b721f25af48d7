"""ArUco marker detection (Sec. 3.1): refined corners [px] of the map markers in one image.

Two stages (why, with the measured times: docs/vision.md):

1. **Locate** the map markers with ``cv2.aruco.ArucoDetector`` on the gray image
   downscaled by ``detection_scale`` (``cv2.INTER_AREA``, a box mean) with one
   adaptive-threshold window.
2. **Detect again at full resolution** in boxes around them: the map markers are
   coplanar, so the corners found give a plane-to-image homography; every map marker
   is projected through it and gets a box of its projected corners plus
   ``roi_margin_px`` + ``roi_margin_rel`` times its side; overlapping boxes merge.
3. **Refine** the corners on the full image with ``cv2.cornerSubPix`` and OpenCV's own
   window rule for ``CORNER_REFINE_SUBPIX`` (the result equals OpenCV's full-resolution
   detection with sub-pixel refinement).

Fallbacks to one detection on the whole full-resolution image: images whose
downscaled smaller side is below ``min_downscaled_side``, frames whose downscaled image
shows no map marker (``full_resolution_fallback``), and a homography whose plane
horizon crosses the image. Ids not in the marker map are ignored; an id seen twice is
dropped (at most one copy can be the object's, and we cannot tell which).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from services.vision.detector.config import DetectorConfig
from services.vision.errors import VisionError

__all__ = ["Box", "MarkerDetector", "to_gray"]

FloatArray = NDArray[np.float64]
Box = tuple[int, int, int, int]  # [px] x0, y0, x1, y1 (exclusive)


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


class MarkerDetector:
    """Refined corners of the map markers seen in a gray image (see the module docstring).

    ``marker_corners_object`` maps marker id -> (4, 3) corners [m] in the object frame in
    OpenCV corner order; ``marker_normal_object`` is the normal of the printed side.
    """

    def __init__(self, marker_corners_object: dict[int, FloatArray],
                 marker_normal_object: FloatArray, config: DetectorConfig) -> None:
        self.marker_corners_object = marker_corners_object
        self.marker_normal_object = marker_normal_object
        self.config = config
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, config.dictionary))
        self._detector = cv2.aruco.ArucoDetector(
            dictionary, config.detector_parameters(refine=False))
        self._scaled_detector = cv2.aruco.ArucoDetector(
            dictionary, config.detector_parameters(scaled=True, refine=False))
        # modules along a marker side: data bits plus the black border on both sides
        self._modules = (dictionary.markerSize
                         + 2 * self._detector.getDetectorParameters().markerBorderBits)
        self._criteria = config.refine_criteria()
        self._roi_params = config.detector_parameters(refine=False)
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

    def _refine(self, gray: np.ndarray, corners: dict[int, FloatArray]) -> dict[int, FloatArray]:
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
            win = min(cfg.corner_refine_win,
                      max(1, round(cfg.corner_refine_relative_win * module)))
            c = cv2.cornerSubPix(gray, c, (win, win), (-1, -1), self._criteria)
            out[mid] = c.reshape(4, 2).astype(np.float64)
        return out
