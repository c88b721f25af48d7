"""Eye-in-hand camera rendering for the simulation (Sec. 3.1, Table A.4).

Renders the PyBullet scene from the camera frame c (OpenCV convention) with the
pinhole intrinsics of ``models.params.CAMERA`` (or a scaled copy), and returns a BGR
image as OpenCV expects it.
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from models.camera import opengl_projection_matrix, pybullet_view_matrix
from models.params import CameraIntrinsics

CAMERA_NEAR, CAMERA_FAR = 0.02, 5.0  # [m] clipping distances of the renderer


def render_bgr(client: int, transform_camera_to_base: np.ndarray,
               intrinsics: CameraIntrinsics) -> np.ndarray:
    """BGR image (H, W, 3) uint8 seen from H_0^c (OpenCV camera axes), TinyRenderer."""
    view = pybullet_view_matrix(transform_camera_to_base)
    proj = opengl_projection_matrix(intrinsics, CAMERA_NEAR, CAMERA_FAR)
    _, _, rgba, _, _ = pb.getCameraImage(
        intrinsics.width, intrinsics.height, viewMatrix=view, projectionMatrix=proj,
        renderer=pb.ER_TINY_RENDERER, flags=pb.ER_NO_SEGMENTATION_MASK, shadow=0,
        lightDirection=[0.3, 0.2, 1.0], lightAmbientCoeff=0.6, lightDiffuseCoeff=0.4,
        lightSpecularCoeff=0.0, physicsClientId=client)
    img = np.asarray(rgba, dtype=np.uint8).reshape(intrinsics.height, intrinsics.width, 4)
    return np.ascontiguousarray(img[:, :, 2::-1])
