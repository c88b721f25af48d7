"""Linearisations about the nominal nodes for the QP (4.68): the torque (4.68f) by
RNEA derivatives, the object origin's pixel (4.34)-(4.36), and the hand-pose twist."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from models.camera import project_jacobian
from models.params import CAMERA
from models.robot import FRAMES

__all__ = ["N_ARM", "camera_poses", "frame_id", "hand_jacobians", "linearise_torques",
           "pixel_jacobians", "twist"]

N_ARM = 7
_ZERO7 = np.zeros(N_ARM)
_IL = np.tril_indices(N_ARM, -1)  # strictly lower triangle of a 7 x 7 matrix
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_FRAME_IDS: dict[tuple[int, str], int] = {}


def frame_id(model: pin.Model, name: str) -> int:
    """Pinocchio frame id of ``models.robot.FRAMES[name]`` in ``model`` (cached)."""
    key = (id(model), name)
    if key not in _FRAME_IDS:
        _FRAME_IDS[key] = model.getFrameId(FRAMES[name])
    return _FRAME_IDS[key]


def linearise_torques(model: pin.Model, data: pin.Data, q: np.ndarray, u: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """tau*_k = D(q*_k) u*_k + g(q*_k) (n, 7), d tau / d q (n, 7, 7) and D(q*_k) (n, 7, 7)
    at the nodes q, u (7, n) [rad, rad/s^2]: the linearised (4.68f).

    Pinocchio's RNEA derivatives at qd = 0 (no velocity terms: the Coriolis part is
    replaced by its bound C_bar, (4.33)).
    """
    n = q.shape[1]
    tau = np.empty((n, N_ARM))
    dtau = np.empty((n, N_ARM, N_ARM))
    M = np.empty((n, N_ARM, N_ARM))
    for k in range(n):
        dtau_dq, _, Mk = pin.computeRNEADerivatives(model, data, q[:, k], _ZERO7, u[:, k])
        tau[k], dtau[k], M[k] = data.tau, dtau_dq, Mk
    M[:, _IL[0], _IL[1]] = M[:, _IL[1], _IL[0]]  # pinocchio fills the upper triangle only
    return tau, dtau, M


def camera_poses(model: pin.Model, data: pin.Data, q: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera poses H_0^c (rotations (n, 3, 3), origins (n, 3) [m]) and their frame
    Jacobians (n, 6, 7) in the base frame (LOCAL_WORLD_ALIGNED) at the nodes q (7, n)."""
    fc = frame_id(model, "camera")
    n = q.shape[1]
    R_c, d_c, J_c = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 6, N_ARM))
    for k in range(n):
        J_c[k] = pin.computeFrameJacobian(model, data, q[:, k], fc, _LWA)
        H = data.oMf[fc]
        R_c[k], d_c[k] = H.rotation, H.translation
    return R_c, d_c, J_c


def hand_jacobians(model: pin.Model, data: pin.Data, q: np.ndarray) -> np.ndarray:
    """Frame Jacobians (n, 6, 7) of the hand in the base frame (LOCAL_WORLD_ALIGNED) at
    the nodes q (7, n)."""
    fh = frame_id(model, "hand")
    J_h = np.empty((q.shape[1], 6, N_ARM))
    for k in range(q.shape[1]):
        J_h[k] = pin.computeFrameJacobian(model, data, q[:, k], fh, _LWA)
    return J_h


def pixel_jacobians(R_c: np.ndarray, d_c: np.ndarray, J_c: np.ndarray, d_o: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, 2) (4.34) of the object origin d_o [m] (3,) (or (n, 3): a moving
    object, one per pose) and their Jacobians w.r.t. q (n, 2, 7) [px/rad] for n camera
    poses.

    p_c = R_c' (d_o - d_c) (4.35); with the camera twist [v; w] = J_c qd in the base
    frame, d p_c / dt = R_c' ([d_o - d_c]_x w - v); the pixel and d(u, v)/d p_c by
    ``models.camera.project_jacobian`` (NaN for a node with the origin behind the camera).
    """
    r = np.asarray(d_o) - d_c  # (n, 3); d_o (3,) or one per camera pose (n, 3)
    p_c = np.einsum("nji,nj->ni", R_c, r)  # R_c' r
    skew = np.zeros((len(r), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -r[:, 2], r[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = r[:, 2], -r[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -r[:, 1], r[:, 0]
    dp_dq = np.einsum("nji,njk->nik", R_c, skew @ J_c[:, 3:] - J_c[:, :3])
    pix, dpix = project_jacobian(p_c, CAMERA)
    return pix, dpix @ dp_dq


def twist(H_target: np.ndarray, H: np.ndarray) -> np.ndarray:
    """[d_target - d [m]; log3(R_target R') [rad]] in the base frame (matches
    LOCAL_WORLD_ALIGNED)."""
    return np.concatenate([H_target[:3, 3] - H[:3, 3],
                           pin.log3(H_target[:3, :3] @ H[:3, :3].T)])
