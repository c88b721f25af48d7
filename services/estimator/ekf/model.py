"""Process and measurement model of the object-pose EKF (3.10a), (3.16)-(3.21), (3.23).

Pure functions, testable on their own. State, input and frames (0 base, c camera
(OpenCV axes), o object):

* ``x = [r_c^o (4), d_c^o (3)]``: Hamilton unit quaternion [w, x, y, z] of R_c^o and
  ``d_c^o = d_0^o - d_0^c`` [m] expressed in the BASE frame.
* ``u = [omega_c (3), v_c (3)]`` (3.15): camera angular velocity [rad/s] in the CAMERA
  frame and camera linear velocity [m/s] in the BASE frame.
* Continuous model (3.16), derived (the printed (3.12)-(3.16) mix conventions, see
  docs/estimator.md)::

      r_dot = -1/2 [0, omega_c] (x) r = -1/2 M(omega_c) r,       d_dot = -v_c

* Euler step (3.17), (3.19a)::

      x_{k+1} = Phi_k x_k + B_k u_k,  Phi_k = blockdiag(E_4 - T_a/2 M(omega), E_3),
                                     B_k u_k = [0; -T_a v]

* Noise Jacobian (3.19b), corrected::

      G_k = T_a * [ 1/2 Xi(r)   0  ]   Xi(r) = [ -r_v^T            ]
                  [ 0           E_3 ]           [ r_0 E_3 - [r_v]x ]

  (``[0, w] (x) r = Xi(r) w``), and ``C_k = E_7`` (3.19c).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.rotations import omega_matrix_world

__all__ = [
    "XI_LEFT_BASIS",
    "distance_measurement_covariance",
    "measurement_covariance",
    "noise_jacobian",
    "omega_left",
    "output_jacobian",
    "project_to_tangent",
    "state_rate",
    "transition",
    "xi_left",
]

FloatArray = NDArray[np.float64]

E3 = np.eye(3)
E7 = np.eye(7)


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


# Constant bases of the maps that are linear in their argument (faster than building
# the matrices element by element): M(w) = w . _M_BASIS, Xi(r) = r . XI_LEFT_BASIS.
_M_BASIS = np.stack([omega_matrix_world(e) for e in E3]).reshape(3, 16)
XI_LEFT_BASIS = np.stack([np.vstack((-e[1:][None, :], e[0] * E3 - _skew(e[1:])))
                          for e in np.eye(4)]).reshape(4, 12)
_XI_RIGHT_BASIS = np.stack([np.vstack((-e[1:][None, :], e[0] * E3 + _skew(e[1:])))
                            for e in np.eye(4)]).reshape(4, 12)


def omega_left(w: FloatArray) -> FloatArray:
    """4x4 M(w) with ``M(w) r = [0, w] (x) r`` (left product, (3.16)): the fast form of
    :func:`models.rotations.omega_matrix_world` for a float array w (3)."""
    return (w @ _M_BASIS).reshape(4, 4)


def xi_left(r: FloatArray) -> FloatArray:
    """4x3 Xi(r) with ``[0, w] (x) r = Xi(r) w`` (left product)."""
    return (r @ XI_LEFT_BASIS).reshape(4, 3)


def _xi_right(r: FloatArray) -> FloatArray:
    """4x3 with ``r (x) [0, w] = Xi_R(r) w`` (right product)."""
    return (r @ _XI_RIGHT_BASIS).reshape(4, 3)


def state_rate(x: ArrayLike, u: ArrayLike) -> FloatArray:
    """Continuous model f(x, u, 0) (3.16a), derived: [-1/2 [0, omega_c] (x) r; -v_c].

    ``x = [r_c^o (4), d_c^o (3) [m, base]]``, ``u = [omega_c (3) [rad/s, camera],
    v_c (3) [m/s, base]]``.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    return np.concatenate((-0.5 * omega_matrix_world(u[:3]) @ x[:4], -u[3:]))


def transition(u: ArrayLike, dt: float) -> tuple[FloatArray, FloatArray]:
    """Euler step (3.17a) as ``x_{k+1} = Phi x_k + B u``: returns (Phi (7x7), B (7x6)).

    Phi is (3.19a) with the derived sign, ``E_4 - dt/2 M(omega_c)``; B maps v_c to
    ``-dt v_c``. Exact for the Euler step because f is linear in x. ``dt`` [s].
    """
    u = np.asarray(u, dtype=float)
    Phi = E7.copy()
    Phi[:4, :4] -= (0.5 * dt) * (u[:3] @ _M_BASIS).reshape(4, 4)
    B = np.zeros((7, 6))
    B[4:, 3:] = -dt * E3
    return Phi, B


def noise_jacobian(x: ArrayLike, dt: float) -> FloatArray:
    """G_k = dF/dw (3.19b), corrected: ``dt * blockdiag(1/2 Xi(r), E_3)`` (7x6)."""
    x = np.asarray(x, dtype=float)
    G = np.zeros((7, 6))
    G[:4, :3] = (0.5 * dt) * xi_left(x[:4])
    G[4:, 3:] = dt * E3
    return G


def measurement_covariance(r_diag: ArrayLike, quat: ArrayLike) -> FloatArray:
    """R_k (3.21a) on the 7-dim output [quaternion (4), d (3)].

    7 entries: ``diag(r_diag)``. 6 entries ``[rotation (3) [rad^2], position (3) [m^2]]``:
    the rotation part, a small rotation vector dtheta of the error in the object frame
    (``q_meas = q (x) exp(dtheta / 2)``), is mapped by ``dq = 1/2 Xi_R(q) dtheta``; a
    radial variance ``mean(rotation) / 4`` along ``q`` keeps the matrix invertible
    (for isotropic rotation noise s^2 the quaternion block is exactly ``s^2/4 E_4``).
    """
    r = np.asarray(r_diag, dtype=float)
    if r.shape == (7,):
        return np.diag(r)
    q = np.asarray(quat, dtype=float)
    Xi = _xi_right(q)
    R = np.zeros((7, 7))
    R[:4, :4] = 0.25 * Xi @ np.diag(r[:3]) @ Xi.T + 0.25 * float(np.mean(r[:3])) * np.outer(q, q)
    R[4:, 4:] = np.diag(r[3:])
    return R


def pinhole_sigmas(depth: float, pixel_noise: float, focal_px: float,
                   marker_baseline: float) -> tuple[float, float, float]:
    """(lateral [m], axial [m], rotation [rad]) standard deviations of a marker-pattern
    pose at ``depth`` [m] from the pinhole model (3.1)-(3.5), for an image point noise
    ``pixel_noise`` [px], focal length ``focal_px`` [px] and a pattern of extent
    ``marker_baseline`` [m]:

    * lateral: a pixel is ``z / f`` metres at depth z, so ``z * s_px / f``;
    * axial: the depth follows from the pattern's image size ``f b / z``, whose error
      ``s_px`` moves it by ``z^2 s_px / (f b)``;
    * rotation: two points a baseline apart, each off by ``z s_px / f``, tilt the
      pattern by ``z s_px / (f b)`` (taken for all three axes).
    """
    z = max(float(depth), 1e-3)
    lateral = z * pixel_noise / focal_px
    return lateral, z * lateral / marker_baseline, lateral / marker_baseline


def distance_measurement_covariance(quat: ArrayLike, t_co: ArrayLike,
                                    rotation_camera_to_base: ArrayLike,
                                    pixel_noise: float, focal_px: float,
                                    baseline: float) -> FloatArray:
    """R_k (3.21a) on [quaternion (4), d (3)] that grows with the distance: the sigmas of
    :func:`pinhole_sigmas` at the depth ``t_co[2]`` [m] of the measurement H_c^o. The
    position block is ``R_0^c diag(lat^2, lat^2, ax^2) (R_0^c)^T`` (the measured d is
    ``R_0^c t_c^o``, the optical axis is the camera's z), the quaternion block that of
    :func:`measurement_covariance` for an isotropic rotation variance ``rot^2``."""
    lat, ax, rot = pinhole_sigmas(float(np.asarray(t_co, dtype=float)[2]), pixel_noise,
                                  focal_px, baseline)
    R = measurement_covariance((rot * rot,) * 3 + (1.0,) * 3, quat)
    R0c = np.asarray(rotation_camera_to_base, dtype=float)
    R[4:, 4:] = R0c @ np.diag([lat * lat, lat * lat, ax * ax]) @ R0c.T
    return R


def output_jacobian(x: ArrayLike, rotation_camera_to_base: ArrayLike) -> FloatArray:
    """6x7 Jacobian of the output error [d_0^o (3), rotation vector in base (3)] w.r.t. x.

    Position: ``d_0^o = d_0^c + d_c^o`` (3.23), so ``d d_0^o / d d_c^o = E_3``. Rotation:
    a state error dq is the left perturbation ``dphi_c = 2 vec(dq (x) r*)`` in the camera
    frame, and ``R_0^o = R_0^c R_c^o`` rotates it to base: ``dphi_0 = R_0^c dphi_c``.
    """
    r = np.asarray(x, dtype=float)[:4]
    R0c = np.asarray(rotation_camera_to_base, dtype=float)
    J = np.zeros((6, 7))
    J[:3, 4:] = E3
    # vec(a (x) r*) = [-r_v, r_0 E_3 + [r_v]x] a
    J[3:, :4] = 2.0 * R0c @ np.hstack((-r[1:][:, None], r[0] * E3 + _skew(r[1:])))
    return J


def project_to_tangent(x: FloatArray, P: FloatArray) -> None:
    """Re-normalise the quaternion of x and project its covariance on the tangent space.

    In place: ``r <- r / |r|``, ``P <- N P N^T`` with ``N = E_4 - r r^T`` on the
    quaternion rows and columns.
    """
    x[:4] /= np.linalg.norm(x[:4])
    r = x[:4]
    N = np.eye(4) - np.outer(r, r)
    P[:4, :] = N @ P[:4, :]
    P[:, :4] = P[:, :4] @ N
    P[:] = 0.5 * (P + P.T)


