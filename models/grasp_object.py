"""The grasp object: a folded aluminium T-profile with three ArUco markers (Sec. 2.1.3).

The thesis' drawing (Fig. 2.4) is missing, so this object is our design, chosen to fit
the thesis' grasp frame (4.4): R_o^g = Rz(-pi) Rx(-pi/2) Ry(phi_g) gives y_g = -z_o,
so the fingers (which close along y_h = y_g) close along z_o, and the approach axis z_g
lies in the x_o-y_o plane. The part therefore has a thin **flange** in the x_o-y_o
plane for the fingers, standing on a **base** in the x_o-z_o plane that carries the
markers facing up (+y_o) towards the camera.

Geometry (object frame o: origin at the centre of the base's bottom face, y_o up
through the flange, x_o along the flange, z_o across it):

- base: 200 x 200 mm (x_o in [-130, 70] mm, z_o in [-100, 100] mm), 2 mm thick
  (y_o in [0, 2] mm);
- flange: folded from the same sheet as a hem, so it is two layers thick (4 mm,
  z_o in [-2, 2] mm), 80 mm high above the base (y_o in [2, 82] mm), 200 mm long;
- the base wings on both sides of the flange make the part symmetric about the flange
  plane, so that it hangs level between two fingers and both grasp variants g and g~
  (4.8) see the same part;
- grasp point g (4.9): on the flange mid-plane, 20 mm below its top edge, above the
  centre of mass (x_o = -30 mm).

Markers: OpenCV ``DICT_4X4_50``, IDs 1..3, 40 mm black square (the side OpenCV's
``estimatePose`` calls ``markerLength``) inside a 5 mm white quiet zone, printed on the
base's top face (normal +y_o), not collinear, spread so that a fingertip in the
camera's view hides at most one of them.

Mass and friction: aluminium (2700 kg/m^3) -> 0.39 kg; a friction coefficient
of 1.0 between fingertip pads (rubber on the SDH2) and aluminium lets a squeeze of a
few newton hold it (2 mu F >= m (g + a)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from models.params import SCENARIO

SHEET_THICKNESS = 0.002  # [m]
BASE_X_RANGE = (-0.13, 0.07)  # [m] extent of base and flange along x_o
BASE_SIZE_Z = 0.20  # [m] along z_o
FLANGE_HEIGHT = 0.08  # [m] above the base, along y_o: the open fingertips (q_h,0) reach
# 42 mm below G, so g must sit higher than that above the base (4.10a)
FLANGE_THICKNESS = 2 * SHEET_THICKNESS  # [m] hemmed: two layers
GRASP_DEPTH = 0.02  # [m] grasp point below the flange's top edge
DENSITY = 2700.0  # [kg/m^3] aluminium
FRICTION = 1.0  # [-] lateral friction used for the object and the fingertips

ARUCO_DICTIONARY = "DICT_4X4_50"
MARKER_SIZE = 0.04  # [m] black square side
MARKER_MARGIN = 0.005  # [m] white quiet zone around it
# marker id -> centre (x_o, z_o) [m] on the base's top face. Two markers sit at the
# far end (-x_o, which faces away from the robot for the poses of (6.3) and so appears
# highest in the image, clear of the fingertips), one on each wing; the third is at the
# near end. Chosen by rendering 100 poses of (6.3) from (6.1a) and (6.1b) and counting
# detections (see docs/object.md).
MARKER_CENTRES: dict[int, tuple[float, float]] = {
    1: (-0.10, 0.07),
    2: (-0.10, -0.07),
    3: (0.04, 0.07),
}


@dataclass(frozen=True)
class BoxPart:
    """A solid box of the object: half extents and centre [m] in the object frame."""

    name: str
    half_extents: tuple[float, float, float]
    centre: tuple[float, float, float]

    @property
    def volume(self) -> float:
        hx, hy, hz = self.half_extents
        return 8.0 * hx * hy * hz


_HALF_X = (BASE_X_RANGE[1] - BASE_X_RANGE[0]) / 2
_MID_X = (BASE_X_RANGE[1] + BASE_X_RANGE[0]) / 2
BOX_PARTS: tuple[BoxPart, ...] = (
    BoxPart("base", (_HALF_X, SHEET_THICKNESS / 2, BASE_SIZE_Z / 2),
            (_MID_X, SHEET_THICKNESS / 2, 0.0)),
    BoxPart("flange", (_HALF_X, FLANGE_HEIGHT / 2, FLANGE_THICKNESS / 2),
            (_MID_X, SHEET_THICKNESS + FLANGE_HEIGHT / 2, 0.0)),
)

TOP_OF_BASE_Y = SHEET_THICKNESS  # [m] the marker plane y_o
FLANGE_TOP_Y = SHEET_THICKNESS + FLANGE_HEIGHT  # [m]
# d_o^g [m] (4.9): above the COM (x_o = _MID_X), so the part hangs without a torque
# about the pads' normal
GRASP_POINT_OBJECT = np.array([_MID_X, FLANGE_TOP_Y - GRASP_DEPTH, 0.0])
PHI_G_RANGE = (0.0, float(np.deg2rad(110.0)))  # [rad] bounds of (4.7c)


def mass() -> float:
    """Mass [kg] of the solid boxes."""
    return DENSITY * sum(p.volume for p in BOX_PARTS)


def centre_of_mass() -> np.ndarray:
    """COM [m] in the object frame."""
    m = np.array([p.volume for p in BOX_PARTS])
    c = np.array([p.centre for p in BOX_PARTS])
    return (m[:, None] * c).sum(axis=0) / m.sum()


def inertia_at_com() -> np.ndarray:
    """3x3 inertia [kg m^2] about the COM, axes parallel to the object frame."""
    com = centre_of_mass()
    inertia = np.zeros((3, 3))
    for part in BOX_PARTS:
        m = DENSITY * part.volume
        a, b, c = (2 * h for h in part.half_extents)
        own = np.diag([m * (b * b + c * c), m * (a * a + c * c), m * (a * a + b * b)]) / 12
        r = np.asarray(part.centre) - com
        inertia += own + m * (r @ r * np.eye(3) - np.outer(r, r))
    return inertia


def marker_corners_object() -> dict[int, np.ndarray]:
    """3D corners [m] of each marker's black square in the object frame, (4, 3) each.

    OpenCV corner order as seen by a camera looking at the marker face: top-left,
    top-right, bottom-right, bottom-left. The markers face +y_o; the image x of a
    marker runs along +x_o and the image y (down) along +z_o.
    """
    s = MARKER_SIZE / 2
    out: dict[int, np.ndarray] = {}
    for mid, (x, z) in MARKER_CENTRES.items():
        out[mid] = np.array([
            [x - s, TOP_OF_BASE_Y, z - s],
            [x + s, TOP_OF_BASE_Y, z - s],
            [x + s, TOP_OF_BASE_Y, z + s],
            [x - s, TOP_OF_BASE_Y, z + s],
        ])
    return out


def rotation_object_to_grasp(phi_g: float, flipped: bool = False) -> np.ndarray:
    """R_o^g(phi_g) = Rz(-pi) Rx(-pi/2) Ry(phi_g) (4.4).

    ``flipped`` gives the alternative grasp frame R_o^g~ = R_o^g Rz(pi) (4.8).
    """
    R = (Rotation.from_euler("z", -np.pi) * Rotation.from_euler("x", -np.pi / 2)
         * Rotation.from_euler("y", phi_g)).as_matrix()
    if flipped:
        R = R @ Rotation.from_euler("z", np.pi).as_matrix()
    return R


def transform_grasp_to_object(phi_g: float, flipped: bool = False) -> np.ndarray:
    """H_o^g: grasp frame g (or g~) in the object frame, (4.4), (4.8), (4.9)."""
    H = np.eye(4)
    H[:3, :3] = rotation_object_to_grasp(phi_g, flipped)
    H[:3, 3] = GRASP_POINT_OBJECT
    return H


def rotation_object_to_base(alpha: float, beta: float, gamma: float) -> np.ndarray:
    """R_0^o = Rx(pi/2) Ry(pi) Rz(alpha) Ry(beta) Rx(gamma) (6.3)."""
    return (Rotation.from_euler("x", np.pi / 2) * Rotation.from_euler("y", np.pi)
            * Rotation.from_euler("z", alpha) * Rotation.from_euler("y", beta)
            * Rotation.from_euler("x", gamma)).as_matrix()


def transform_object_to_base(
    position: np.ndarray | list[float], alpha: float, beta: float, gamma: float
) -> np.ndarray:
    """H_0^o from a position d_0^o [m] and the angles of (6.3) [rad]."""
    H = np.eye(4)
    H[:3, :3] = rotation_object_to_base(alpha, beta, gamma)
    H[:3, 3] = np.asarray(position, dtype=float)
    return H


def random_object_pose(seed: int) -> np.ndarray:
    """H_0^o drawn as in the Monte-Carlo study of Sec. 6.3 (6.3), from ``seed``.

    Position uniform in [0.6, 0.75] x [-0.2, 0.2] x [0.15, 0.25] m; alpha, gamma
    uniform in +-2.5 deg, beta in +-15 deg.
    """
    rng = np.random.default_rng(seed)
    position = rng.uniform(SCENARIO.object_xyz_min, SCENARIO.object_xyz_max)
    ag = SCENARIO.object_alpha_gamma_max
    alpha, gamma = rng.uniform(-ag, ag, size=2)
    beta = rng.uniform(-SCENARIO.object_beta_max, SCENARIO.object_beta_max)
    return transform_object_to_base(position, alpha, beta, gamma)
