"""What the eye-in-hand camera can see of the markers (issue 14).

Three things decide whether an image of the object gives a pose (Sec. 3.1, (3.6)):

* **the hand**: the camera is fixed to link 7 beside the SDH2 (Table A.1 rows 7->c,
  7->h), so with the fingers at rest (q_h,0) the fingers cover the same image region
  in every image: the lower part of the image, towards the robot. ``HandOcclusion``
  projects the hand's and fingers' collision shapes of ``models.robot_description``
  (3.1)-(3.5) into the image and fills their convex hulls: a fixed mask, computed once
  per camera and finger configuration;
* **the image bounds and the marker's tilt**: a marker is seen when its four corners
  lie inside the image by a margin, outside the hand's mask, and its face is turned to
  the camera (the angle between its normal and the viewing ray below a limit);
* **the conditioning**: the first-order 1-sigma of the PnP pose from the seen corners
  (``models.camera.pose_std``, the figure vision's acceptance (3.6) uses).

All pure numpy / OpenCV on the model; no renderer. ``tests/test_visibility.py`` checks
the mask against PyBullet renders of the hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from models import grasp_object as obj
from models.camera import pose_std, project, project_points
from models.errors import ModelError
from models.params import HAND, CameraIntrinsics
from models.robot import Robot
from models.robot_description import Box, ConvexMesh, Cylinder, Shape, build_description

__all__ = ["HAND_LINK_PREFIXES", "HandOcclusion", "MarkerView", "VisibilityError",
           "marker_views", "pose_std", "shape_vertices"]  # pose_std: re-exported

FloatArray = NDArray[np.float64]
#: links whose shapes can cover the image: the SDH2 base and its fingers
HAND_LINK_PREFIXES = ("hand", "sdh2_")
#: points closer than this to the camera plane [m] are not projected (none of the
#: hand's are: its nearest vertex lies ~0.05 m in front of the camera)
MIN_DEPTH = 0.005
CYLINDER_SIDES = 16


class VisibilityError(ModelError):
    """Bad input to the visibility model."""


def _rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF fixed-axis roll, pitch, yaw: Rz(yaw) Ry(pitch) Rx(roll)."""
    return pin.rpy.rpyToMatrix(*map(float, rpy))


def shape_vertices(shape: Shape) -> FloatArray:
    """Points (N, 3) [m] in the link frame whose convex hull is the shape (a cylinder as
    a prism of ``CYLINDER_SIDES`` sides around it, which contains it)."""
    if isinstance(shape, ConvexMesh):
        return np.asarray(shape.vertices, dtype=float)
    if isinstance(shape, Box):
        half = np.asarray(shape.size, dtype=float) / 2.0
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        local = signs * half
    elif isinstance(shape, Cylinder):
        a = np.linspace(0.0, 2.0 * np.pi, CYLINDER_SIDES, endpoint=False)
        r = shape.radius / np.cos(np.pi / CYLINDER_SIDES)  # circumscribed polygon
        ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        local = np.concatenate([np.column_stack([ring, np.full(len(a), z)])
                                for z in (-shape.length / 2, shape.length / 2)])
    else:
        raise VisibilityError(f"unknown shape {shape!r}")
    return local @ _rpy_matrix(shape.rpy).T + np.asarray(shape.xyz, dtype=float)


class HandOcclusion:
    """The image region the hand covers, as a raster mask (module docstring).

    Args:
        intrinsics: the camera.
        q_h: finger angles [rad] (default q_h,0 of Table A.3).
        cell_px: the mask's cell size [px of the image]; a cell is occluded when any
            part of it is.
    """

    def __init__(self, intrinsics: CameraIntrinsics, q_h: np.ndarray | None = None,
                 cell_px: float = 4.0) -> None:
        if cell_px <= 0:
            raise VisibilityError(f"cell_px must be > 0, got {cell_px}")
        self.intrinsics = intrinsics
        self.cell_px = float(cell_px)
        self.polygons_px = self._hull_polygons(intrinsics, q_h)
        shape = (int(np.ceil(intrinsics.height / cell_px)),
                 int(np.ceil(intrinsics.width / cell_px)))
        self.mask = np.zeros(shape, dtype=np.uint8)
        for poly in self.polygons_px:
            self._fill(self.mask, poly)

    @staticmethod
    def _hull_polygons(intrinsics: CameraIntrinsics,
                       q_h: np.ndarray | None) -> list[FloatArray]:
        robot = Robot(HAND.q_h0 if q_h is None else q_h)
        model, data = robot.model, robot.model.createData()
        pin.framesForwardKinematics(model, data, np.zeros(model.nq))
        camera = data.oMf[model.getFrameId("camera")]
        polygons = []
        for link in build_description().links:
            if not link.name.startswith(HAND_LINK_PREFIXES) or not link.shapes:
                continue
            link_in_camera = camera.actInv(data.oMf[model.getFrameId(link.name)])
            for shape in link.shapes:
                pts = shape_vertices(shape) @ link_in_camera.rotation.T \
                    + link_in_camera.translation
                pts = pts[pts[:, 2] > MIN_DEPTH]
                if len(pts) < 3:
                    continue
                px = project(pts, intrinsics)
                hull = cv2.convexHull(px.astype(np.float32)).reshape(-1, 2)
                polygons.append(hull.astype(float))
        return polygons

    def _fill(self, raster: np.ndarray, polygon_px: np.ndarray) -> None:
        """Set the cells a convex polygon [px] touches (its hull grown by half a cell)."""
        cells = np.asarray(polygon_px, dtype=float) / self.cell_px - 0.5
        centre = cells.mean(axis=0)
        grown = centre + (cells - centre) + np.sign(cells - centre) * 0.5
        cv2.fillConvexPoly(raster, np.round(grown * 16).astype(np.int32), 1,
                           lineType=cv2.LINE_8, shift=4)

    def covers(self, polygon_px: np.ndarray, margin_px: float = 0.0) -> bool:
        """Whether the hand covers any part of a convex polygon (N, 2) [px] grown by
        ``margin_px`` (a marker's quad with its quiet zone)."""
        poly = np.asarray(polygon_px, dtype=float)
        if poly.ndim != 2 or poly.shape[1] != 2 or not np.all(np.isfinite(poly)):
            raise VisibilityError(f"polygon must be finite (N, 2) pixels, got {poly}")
        centre = poly.mean(axis=0)
        d = poly - centre
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        grown = centre + d * (1.0 + margin_px / np.maximum(norm, 1e-9))
        probe = np.zeros_like(self.mask)
        self._fill(probe, grown)
        return bool(np.any(probe & self.mask))

    def covered_fraction(self) -> float:
        """The share of the image the hand covers."""
        return float(self.mask.mean())


@dataclass(frozen=True)
class MarkerView:
    """One marker as a camera pose would see it."""

    marker_id: int
    corners_px: FloatArray  # (4, 2) [px], NaN behind the camera
    image_margin_px: float  # [px] smallest distance of a corner inside the image (< 0 out)
    occluded: bool  # the hand covers part of it (with the quiet zone)
    tilt: float  # [rad] angle between the marker's normal and the ray to its centre
    side_px: float  # [px] shortest side of the projected square

    def seen(self, margin_px: float, max_tilt: float, min_side_px: float) -> bool:
        """Whether detection can expect it: inside by ``margin_px``, not covered,
        tilted at most ``max_tilt`` [rad], its sides at least ``min_side_px``."""
        return (self.image_margin_px >= margin_px and not self.occluded
                and self.tilt <= max_tilt and self.side_px >= min_side_px)


def marker_views(transform_object_to_camera: np.ndarray, intrinsics: CameraIntrinsics,
                 occlusion: HandOcclusion | None) -> dict[int, MarkerView]:
    """How each marker of ``models.grasp_object`` appears for H_c^o (4x4)."""
    H = np.asarray(transform_object_to_camera, dtype=float)
    if H.shape != (4, 4) or not np.all(np.isfinite(H)):
        raise VisibilityError(f"transform_object_to_camera must be a finite 4x4, got {H}")
    normal_c = H[:3, :3] @ np.array([0.0, 1.0, 0.0])  # markers face +y_o (top face)
    quiet = obj.MARKER_MARGIN / obj.MARKER_SIZE  # quiet zone per side length
    out = {}
    for mid, corners in obj.marker_corners_object().items():
        px = project_points(corners, H, intrinsics)
        centre_c = H[:3, :3] @ corners.mean(axis=0) + H[:3, 3]
        ray = centre_c / max(np.linalg.norm(centre_c), 1e-12)
        tilt = float(np.arccos(np.clip(-ray @ normal_c, -1.0, 1.0)))
        if not np.all(np.isfinite(px)):
            out[mid] = MarkerView(mid, px, -np.inf, True, tilt, 0.0)
            continue
        margin = float(np.min(np.concatenate([
            px - 0.0, np.array([intrinsics.width - 1.0, intrinsics.height - 1.0]) - px])))
        sides = np.linalg.norm(px - np.roll(px, 1, axis=0), axis=1)
        occluded = occlusion is not None and occlusion.covers(px, quiet * float(sides.max()))
        out[mid] = MarkerView(mid, px, margin, occluded, tilt, float(sides.min()))
    return out
