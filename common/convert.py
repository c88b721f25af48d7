"""Conversions between wire messages and numpy transforms."""

from __future__ import annotations

import numpy as np

from models.rotations import matrix_from_quat, quat_from_matrix
from schemas.types import Pose


def pose_from_matrix(transform: np.ndarray) -> Pose:
    """A 4x4 homogeneous transform H (2.2) as a wire ``Pose`` (quaternion [w, x, y, z])."""
    H = np.asarray(transform, dtype=float)
    return Pose(position=H[:3, 3].tolist(), quat_wxyz=quat_from_matrix(H[:3, :3]).tolist())


def matrix_from_pose(pose: Pose) -> np.ndarray:
    """The 4x4 homogeneous transform of a wire ``Pose``."""
    H = np.eye(4)
    H[:3, :3] = matrix_from_quat(np.asarray(pose.quat_wxyz))
    H[:3, 3] = pose.position
    return H
