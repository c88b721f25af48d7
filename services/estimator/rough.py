"""A rough object pose from a ``"rough"`` vision measurement (issue 14).

One marker far away fits two poses almost equally well (the planar ambiguity of a
square, (3.6)); vision sends both (``CameraPoseMeasurement.alternatives``). The object
stands on a horizontal support ((6.3): alpha and gamma within +-2.5 deg), so the
candidate whose y_o axis (the markers' normal, the top face's) is nearest the base's
vertical is the one meant; its rotation is then put upright (yaw kept), the prior
the support gives. A candidate tilted by more than ``MAX_TILT`` leaves no rough pose:
neither branch is an object on its support.

The result is a hint where to look from (``services.planner.viewpoint``), published
with ``rough=True`` and ``valid=False``; it never enters the filter.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: [rad] largest tilt of y_o from the vertical a rough candidate may have
MAX_TILT = float(np.deg2rad(20.0))
#: the rough pose's covariance: 3 cm and 0.2 rad (1 sigma) per axis, a single marker's
#: depth and the yaw left to the support prior
ROUGH_COVARIANCE = np.diag([0.03**2] * 3 + [0.2**2] * 3)
UP = np.array([0.0, 0.0, 1.0])


def tilt_from_vertical(transform_object_to_base: np.ndarray) -> float:
    """Angle [rad] between the object's y_o axis and the base's z axis."""
    y_o = np.asarray(transform_object_to_base, dtype=float)[:3, 1]
    return float(np.arccos(np.clip(y_o @ UP / np.linalg.norm(y_o), -1.0, 1.0)))


def upright(transform_object_to_base: np.ndarray) -> np.ndarray:
    """H_0^o with y_o turned onto the vertical about the horizontal axis y_o x z (its
    yaw about the vertical kept), position unchanged."""
    H = np.asarray(transform_object_to_base, dtype=float).copy()
    y_o = H[:3, 1] / np.linalg.norm(H[:3, 1])
    axis = np.cross(y_o, UP)
    s, c = np.linalg.norm(axis), float(y_o @ UP)
    if s > 1e-12:
        k = axis / s
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + s * K + (1 - c) * K @ K  # rotation by atan2(s, c) about k
        H[:3, :3] = R @ H[:3, :3]
    return H


def rough_pose(candidates_object_to_camera: Sequence[np.ndarray],
               transform_camera_to_base: np.ndarray) -> np.ndarray | None:
    """The rough H_0^o of the module docstring from the candidates H_c^o and the camera
    pose H_0^c at the image's exposure, or None when every candidate is tilted by more
    than ``MAX_TILT``."""
    if not candidates_object_to_camera:
        return None
    H0c = np.asarray(transform_camera_to_base, dtype=float)
    poses = [H0c @ np.asarray(H, dtype=float) for H in candidates_object_to_camera]
    tilts = [tilt_from_vertical(H) for H in poses]
    k = int(np.argmin(tilts))
    if tilts[k] > MAX_TILT:
        return None
    return upright(poses[k])
