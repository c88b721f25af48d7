"""Rotations, unit quaternions and homogeneous transforms (2.1)-(2.3), (3.7)-(3.14).

Conventions (used by every function here):

* Quaternions are **Hamilton** quaternions stored as ``[w, x, y, z]`` (scalar first),
  as the thesis' r = [r0, r1, r2, r3] (3.7). ``q`` and ``-q`` are the same rotation.
  SciPy and PyBullet store ``[x, y, z, w]``; convert with :func:`quat_to_xyzw` /
  :func:`quat_from_xyzw`, never by hand.
* A quaternion ``q`` and a matrix ``R = matrix_from_quat(q)`` describe the same
  *active* rotation: ``R @ v`` equals the vector part of ``q (x) [0, v] (x) conj(q)``.
  For the pose of frame j in frame i, ``R_i^j`` maps coordinates in j to coordinates
  in i (``p_i = R_i^j p_j + d_i^j``), and composition is
  ``R_i^k = R_i^j R_j^k``  <->  ``r_i^k = r_i^j (x) r_j^k``.
* Angles in [rad], angular velocities in [rad/s].

Thesis errata (derived and tested here, see ``tests/test_rotations.py``):

* (3.8) prints the product with ``- r_{1:3} x rbar_{1:3}``; that is the order-reversed
  (JPL/Shuster) product. With (3.10b) and (3.13), which are Hamilton, the consistent
  product is ``+ r_{1:3} x rbar_{1:3}`` (:func:`quat_multiply`).
* (3.10b) has transcription errors: entry (1,3) must read ``2 (r1 r3 + r0 r2)``,
  entry (2,3) ``2 (r2 r3 - r0 r1)`` and entry (3,2) ``2 (r2 r3 + r0 r1)``
  (:func:`matrix_from_quat`).
* (3.10a) picks signs with ``sign(.)``, which fails for half-turns (r0 = 0); we use
  Shepperd's method instead (:func:`quat_from_matrix`).
* (3.13) is the matrix of the *right* product: ``Omega(w) q = q (x) [0, w]``, i.e.
  (3.12) with w in the frame the quaternion rotates *from* (body frame):
  :func:`omega_matrix`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.errors import ModelError

__all__ = [
    "homogeneous",
    "invert_homogeneous",
    "matrix_from_quat",
    "omega_matrix",
    "omega_matrix_body",
    "omega_matrix_world",
    "quat_align_sign",
    "quat_conjugate",
    "quat_from_axis_angle",
    "quat_from_matrix",
    "quat_from_xyzw",
    "quat_identity",
    "quat_multiply",
    "quat_normalize",
    "quat_rate_body",
    "quat_rate_world",
    "quat_to_xyzw",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_angle_between",
]

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------------------
# Elementary rotations and homogeneous transforms (2.1)-(2.3)
# --------------------------------------------------------------------------------------
def rot_x(angle: float) -> FloatArray:
    """Elementary rotation R_{x,psi} about the x axis by ``angle`` [rad] (2.1c)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> FloatArray:
    """Elementary rotation R_{y,theta} about the y axis by ``angle`` [rad] (2.1b)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> FloatArray:
    """Elementary rotation R_{z,phi} about the z axis by ``angle`` [rad] (2.1a)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def homogeneous(R: ArrayLike, d: ArrayLike) -> FloatArray:
    """Homogeneous transform H_i^j = [[R_i^j, d_i^j], [0^T, 1]] (2.2); d in [m]."""
    H = np.eye(4)
    H[:3, :3] = np.asarray(R, dtype=float).reshape(3, 3)
    H[:3, 3] = np.asarray(d, dtype=float).reshape(3)
    return H


def invert_homogeneous(H: ArrayLike) -> FloatArray:
    """Inverse H_j^i = [[R^T, -R^T d], [0^T, 1]] of H_i^j = [[R, d], [0^T, 1]] (2.3)."""
    H = np.asarray(H, dtype=float)
    if H.shape != (4, 4):
        raise ModelError(f"expected a 4x4 homogeneous transform, got shape {H.shape}")
    R_T = H[:3, :3].T
    out = np.eye(4)
    out[:3, :3] = R_T
    out[:3, 3] = -R_T @ H[:3, 3]
    return out


# --------------------------------------------------------------------------------------
# Quaternion algebra (3.7), (3.8), Hamilton, [w, x, y, z]
# --------------------------------------------------------------------------------------
def quat_identity() -> FloatArray:
    """The identity rotation [1, 0, 0, 0] ([w, x, y, z])."""
    return np.array([1.0, 0.0, 0.0, 0.0])


def quat_from_axis_angle(axis: ArrayLike, angle: float) -> FloatArray:
    """r = [cos(a/2), n sin(a/2)] (3.7), ``axis`` n normalised here, ``angle`` a [rad]."""
    n = np.asarray(axis, dtype=float).reshape(3)
    norm = np.linalg.norm(n)
    if norm == 0.0:
        raise ModelError("rotation axis must be non-zero")
    half = 0.5 * angle
    return np.concatenate(([np.cos(half)], np.sin(half) * n / norm))


def quat_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product a (x) b of [w, x, y, z] quaternions (3.8, sign of the cross term
    corrected to Hamilton: matrix_from_quat(a (x) b) = matrix_from_quat(a) @ ...(b)).

    Broadcasts over leading dimensions (``(..., 4)``).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    v = aw * bv + bw * av + np.cross(av, bv)
    return np.concatenate((w, v), axis=-1)


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """Conjugate [w, -x, -y, -z]; the inverse rotation for a unit quaternion."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: ArrayLike) -> FloatArray:
    """q / ||q||_2 (3.7: ||r||_2 = 1); raises ``ValueError`` for a zero quaternion."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0.0) or not np.all(np.isfinite(norm)):
        raise ModelError("cannot normalise a zero or non-finite quaternion")
    return q / norm


def quat_align_sign(q: ArrayLike, reference: ArrayLike) -> FloatArray:
    """Return q or -q, whichever is closer to ``reference`` (q.reference >= 0).

    Both are the same rotation; use this before averaging or before a Kalman update so
    the innovation is small (Sec. 3.2). Ties (dot product 0) keep ``q``.
    """
    q = np.asarray(q, dtype=float)
    ref = np.asarray(reference, dtype=float)
    dot = np.sum(q * ref, axis=-1, keepdims=True)
    return np.where(dot < 0.0, -q, q)


def quat_to_xyzw(q: ArrayLike) -> FloatArray:
    """[w, x, y, z] -> [x, y, z, w] (SciPy ``Rotation.from_quat``, PyBullet)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate((q[..., 1:], q[..., :1]), axis=-1)


def quat_from_xyzw(q_xyzw: ArrayLike) -> FloatArray:
    """[x, y, z, w] (SciPy ``Rotation.as_quat``, PyBullet) -> [w, x, y, z]."""
    q = np.asarray(q_xyzw, dtype=float)
    return np.concatenate((q[..., 3:], q[..., :3]), axis=-1)


# --------------------------------------------------------------------------------------
# Quaternion <-> rotation matrix (3.9), (3.10)
# --------------------------------------------------------------------------------------
def matrix_from_quat(q: ArrayLike) -> FloatArray:
    """Rotation matrix of a [w, x, y, z] quaternion, corrected (3.10b).

    ``q`` is normalised first, so any non-zero quaternion is accepted. Broadcasts over
    leading dimensions: ``(..., 4) -> (..., 3, 3)``.
    """
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    R = np.empty(np.shape(w) + (3, 3))
    R[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[..., 0, 1] = 2.0 * (x * y - w * z)
    R[..., 0, 2] = 2.0 * (x * z + w * y)
    R[..., 1, 0] = 2.0 * (x * y + w * z)
    R[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[..., 1, 2] = 2.0 * (y * z - w * x)
    R[..., 2, 0] = 2.0 * (x * z - w * y)
    R[..., 2, 1] = 2.0 * (y * z + w * x)
    R[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R


def quat_from_matrix(R: ArrayLike) -> FloatArray:
    """Unit quaternion [w, x, y, z] of a rotation matrix (3.10a), Shepperd's method.

    Robust for every rotation, including half-turns where (3.10a)'s ``sign`` choice
    breaks down: it takes the square root of the largest of 1 + trace, 1 + 2 r11 - trace,
    ... and derives the other components from off-diagonal sums/differences. The result
    is canonicalised to w >= 0. Broadcasts: ``(..., 3, 3) -> (..., 4)``.
    """
    R = np.asarray(R, dtype=float)
    if R.shape == (3, 3):
        return _quat_from_one_matrix(R)
    if R.shape[-2:] != (3, 3):
        raise ModelError(f"expected (..., 3, 3) rotation matrices, got shape {R.shape}")
    r11, r12, r13 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r21, r22, r23 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r31, r32, r33 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    trace = r11 + r22 + r33
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2
    cand = np.stack(
        (1.0 + trace, 1.0 + r11 - r22 - r33, 1.0 - r11 + r22 - r33, 1.0 - r11 - r22 + r33),
        axis=-1,
    )
    k = np.argmax(cand, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 0.0))
    # Rows: the quaternion when w, x, y or z is the largest component (s = 4 * that comp.).
    options = np.stack(
        (
            np.stack((0.25 * s, (r32 - r23) / s, (r13 - r31) / s, (r21 - r12) / s), -1),
            np.stack(((r32 - r23) / s, 0.25 * s, (r12 + r21) / s, (r13 + r31) / s), -1),
            np.stack(((r13 - r31) / s, (r12 + r21) / s, 0.25 * s, (r23 + r32) / s), -1),
            np.stack(((r21 - r12) / s, (r13 + r31) / s, (r23 + r32) / s, 0.25 * s), -1),
        ),
        axis=-2,
    )
    q = np.take_along_axis(options, k[..., None, None], -2)[..., 0, :]
    q = quat_normalize(q)
    return np.where(q[..., :1] < 0.0, -q, q)


def _quat_from_one_matrix(R: FloatArray) -> FloatArray:
    """:func:`quat_from_matrix` of one (3, 3) matrix in scalar arithmetic (the same
    Shepperd cases; ~10x faster than the broadcasting form for a single rotation)."""
    (r11, r12, r13), (r21, r22, r23), (r31, r32, r33) = R.tolist()
    trace = r11 + r22 + r33
    cand = (1.0 + trace, 1.0 + r11 - r22 - r33, 1.0 - r11 + r22 - r33, 1.0 - r11 - r22 + r33)
    k = max(range(4), key=cand.__getitem__)
    s = 2.0 * math.sqrt(max(cand[k], 0.0))
    if k == 0:
        q = (0.25 * s, (r32 - r23) / s, (r13 - r31) / s, (r21 - r12) / s)
    elif k == 1:
        q = ((r32 - r23) / s, 0.25 * s, (r12 + r21) / s, (r13 + r31) / s)
    elif k == 2:
        q = ((r13 - r31) / s, (r12 + r21) / s, 0.25 * s, (r23 + r32) / s)
    else:
        q = ((r21 - r12) / s, (r13 + r31) / s, (r23 + r32) / s, 0.25 * s)
    n = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[0] < 0.0 else 1.0
    return np.array([sign * c / n for c in q])


def rotation_angle_between(Ra: ArrayLike, Rb: ArrayLike) -> float:
    """Angle [rad] in [0, pi] of the relative rotation R = Ra^T Rb (geodesic distance).

    atan2(|vee(R - R^T)| / 2, (trace R - 1) / 2): sin and cos of the angle, accurate
    near 0 and pi (unlike arccos((trace - 1) / 2) alone).
    """
    R = np.asarray(Ra, dtype=float).T @ np.asarray(Rb, dtype=float)
    (r11, r12, r13), (r21, r22, r23), (r31, r32, r33) = R.tolist()
    sin_angle = 0.5 * math.hypot(r32 - r23, r13 - r31, r21 - r12)
    cos_angle = 0.5 * (r11 + r22 + r33 - 1.0)
    return math.atan2(sin_angle, cos_angle)


# --------------------------------------------------------------------------------------
# Quaternion kinematics (3.12)-(3.14)
# --------------------------------------------------------------------------------------
def omega_matrix_body(omega: ArrayLike) -> FloatArray:
    """4x4 Omega(w) with ``Omega(w) q = q (x) [0, w]`` (thesis (3.13), right product).

    So ``q_dot = 1/2 Omega(w_body) q`` (3.14) when ``q`` rotates body -> reference and
    ``w_body`` is the body's angular velocity relative to the reference frame, expressed
    in the **body** frame. Skew-symmetric.
    """
    wx, wy, wz = np.asarray(omega, dtype=float).reshape(3)
    return np.array(
        [
            [0.0, -wx, -wy, -wz],
            [wx, 0.0, wz, -wy],
            [wy, -wz, 0.0, wx],
            [wz, wy, -wx, 0.0],
        ]
    )


def omega_matrix_world(omega: ArrayLike) -> FloatArray:
    """4x4 matrix with ``M(w) q = [0, w] (x) q`` (left product).

    So ``q_dot = 1/2 M(w_world) q`` when ``q`` rotates body -> reference and ``w_world``
    is the body's angular velocity expressed in the **reference** (world) frame.
    Skew-symmetric; differs from :func:`omega_matrix_body` in the sign of the 3x3 block.
    """
    wx, wy, wz = np.asarray(omega, dtype=float).reshape(3)
    return np.array(
        [
            [0.0, -wx, -wy, -wz],
            [wx, 0.0, -wz, wy],
            [wy, wz, 0.0, -wx],
            [wz, -wy, wx, 0.0],
        ]
    )


def omega_matrix(omega: ArrayLike) -> FloatArray:
    """Thesis Omega (3.13): ``q_dot = 1/2 Omega(w) q`` (3.14) with w in the BODY frame.

    Alias of :func:`omega_matrix_body` (``Omega(w) q = q (x) [0, w]``, (3.12)).
    For the EKF state r_c^o (object in camera) with a static object and a moving
    camera, the rate is ``-1/2 [0, w_c] (x) r_c^o`` with w_c in the camera frame, i.e.
    ``quat_rate_world(r_c^o, -w_c)``.
    """
    return omega_matrix_body(omega)


def quat_rate_body(q: ArrayLike, omega: ArrayLike) -> FloatArray:
    """q_dot = 1/2 q (x) [0, w_body] (3.12); ``q`` rotates body -> world, w in [rad/s]."""
    w = np.concatenate(([0.0], np.asarray(omega, dtype=float).reshape(3)))
    return 0.5 * quat_multiply(q, w)


def quat_rate_world(q: ArrayLike, omega: ArrayLike) -> FloatArray:
    """q_dot = 1/2 [0, w_world] (x) q; ``q`` rotates body -> world, w in [rad/s]."""
    w = np.concatenate(([0.0], np.asarray(omega, dtype=float).reshape(3)))
    return 0.5 * quat_multiply(w, q)
