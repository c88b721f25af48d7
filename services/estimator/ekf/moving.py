"""Constant-velocity process model of the object-pose EKF (issue 17): (3.16)-(3.19) with
the object's twist in the state.

Pure functions, the counterpart of :mod:`.model` for a moving object. Frames: 0 base,
c camera (OpenCV axes), o object.

* ``x = [r_c^o (4), d_c^o (3) [m, base], v_o (3) [m/s, base], w_o (3) [rad/s, base]]``
  (13): the still model's state (:mod:`.model`) and the object's linear velocity (of its
  origin) and angular velocity, both in the BASE frame.
* ``u = [omega_c (3) [rad/s, camera], v_c (3) [m/s, base], vec(R_c^0) (9, row-major)]``
  (15): the still model's input (3.15) and the camera's orientation
  ``R_c^0 = (R_0^c)^T``, known from the joint state like the camera twist. Held over a
  step like the rest of u (mean of both ends, or the zero-order hold).
* Continuous model, derived as (3.16): ``R_c^o = R_c^0 R_0^o`` with
  ``d/dt R_c^0 = -[omega_c]x R_c^0`` and ``d/dt R_0^o = [w_o]x R_0^o``, so
  ``d/dt R_c^o = -[omega_c - R_c^0 w_o]x R_c^o``; in Hamilton quaternions (left product)::

      r_dot = -1/2 [0, omega_c - R_c^0 w_o] (x) r,   d_dot = v_o - v_c,
      v_o_dot = a_v,   w_o_dot = a_w                 (a: white accelerations)

* Euler step (3.17) ``x_{k+1} = x_k + T_a f(x_k, u_k)``. It is no longer linear in x
  (the product of w_o and r), so the transition is the Jacobian F (3.19a, extended)::

      F = [ E_4 - T_a/2 M(omega_rel)   0     0        T_a/2 Xi(r) R_c^0 ]
          [ 0                          E_3   T_a E_3  0                 ]
          [ 0                          0     E_3      0                 ]
          [ 0                          0     0        E_3               ]

  with ``omega_rel = omega_c - R_c^0 w_o`` and ``M``, ``Xi`` of :mod:`.model`.
* Noise (3.19b, extended) on [w_omega (3), w_v (3) (the input noise, u_true = u - w),
  a_v (3), a_w (3)]: ``G = T_a blockdiag(1/2 Xi(r), E_3, E_3, E_3)`` (13x12).
* Measurement: the pose only, ``y = [r_c^o, d_c^o]``: ``C = [E_7, 0]`` (3.19c, extended).

**Constant turn** (``x`` of 14, :data:`TURNING_STATE_DIM`): a turn rate ``omega``
[rad/s] about the base z axis appended; the linear velocity turns at it (an arc, a
turntable), independent of w_o::

      v_o_dot = omega e_z x v_o,   omega_dot = a_omega

so F gets ``F[v, v] = E_3 + T_a omega [e_z]x`` and ``F[v, omega] = T_a e_z x v_o``, G a
last column ``T_a`` for a_omega on omega, the output one more row (omega itself).
Every function below takes either state: the turn applies when ``len(x) == 14``.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray

from services.estimator.ekf.model import omega_left, output_jacobian, xi_left

__all__ = [
    "MOVING_INPUT_DIM",
    "MOVING_MEASUREMENT_JACOBIAN",
    "MOVING_STATE_DIM",
    "MovingEKF",
    "TURNING_STATE_DIM",
    "moving_initial_state",
    "moving_input",
    "moving_measurement",
    "moving_measurement_jacobian",
    "moving_noise_jacobian",
    "moving_output_jacobian",
    "moving_process_noise",
    "moving_state_rate",
    "moving_step",
    "moving_transition_jacobian",
]

FloatArray = NDArray[np.float64]

MOVING_STATE_DIM = 13
TURNING_STATE_DIM = 14  # constant turn: omega appended
MOVING_INPUT_DIM = 15
#: C_k = [E_7, 0] (3.19c): the measurement is the pose of the state
MOVING_MEASUREMENT_JACOBIAN = np.hstack((np.eye(7), np.zeros((7, 6))))
MOVING_MEASUREMENT_JACOBIAN.setflags(write=False)
_TURNING_MEASUREMENT_JACOBIAN = np.hstack((np.eye(7), np.zeros((7, 7))))
_TURNING_MEASUREMENT_JACOBIAN.setflags(write=False)
_DV = (np.arange(4, 7), np.arange(7, 10))  # F[d, v] = T_a E_3, element by element
#: [e_z]x: v_o_dot = omega [e_z]x v_o (constant turn)
_EZ_CROSS = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


def _turning(x: FloatArray) -> bool:
    return x.shape[0] == TURNING_STATE_DIM


def _rotation_base_to_camera(u: FloatArray) -> FloatArray:
    return u[6:15].reshape(3, 3)


def moving_input(u: ArrayLike, rotation_camera_to_base: ArrayLike) -> FloatArray:
    """The 15-entry input of the moving model: ``[u (3.15) (6), vec((R_0^c)^T) (9)]``.

    ``u = [omega_c [rad/s, camera], v_c [m/s, base]]``; ``rotation_camera_to_base`` is
    R_0^c of the same joint state.
    """
    R0c = np.asarray(rotation_camera_to_base, dtype=float)
    return np.concatenate((np.asarray(u, dtype=float)[:6], R0c.T.ravel()))


def _relative_angular_velocity(x: FloatArray, u: FloatArray) -> FloatArray:
    """``omega_c - R_c^0 w_o`` [rad/s, camera]: the object's rate relative to the camera."""
    return u[:3] - _rotation_base_to_camera(u) @ x[10:13]


def moving_state_rate(x: ArrayLike, u: ArrayLike) -> FloatArray:
    """f(x, u, 0) of the constant-velocity model (3.16, extended; module docstring):
    ``[-1/2 [0, omega_c - R_c^0 w_o] (x) r; v_o - v_c; 0; 0]`` (13); constant turn
    (14): ``v_o_dot = omega e_z x v_o`` and ``omega_dot = 0`` instead."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    f = np.zeros(x.shape[0])
    f[:4] = -0.5 * omega_left(_relative_angular_velocity(x, u)) @ x[:4]
    f[4:7] = x[7:10] - u[3:6]
    if _turning(x):
        f[7:10] = x[13] * (_EZ_CROSS @ x[7:10])
    return f


def moving_step(x: ArrayLike, u: ArrayLike, dt: float) -> FloatArray:
    """Euler step (3.17a) ``x + dt f(x, u)`` over ``dt`` [s] with the held input u (15)."""
    x = np.asarray(x, dtype=float)
    return x + dt * moving_state_rate(x, u)


def moving_transition_jacobian(x: ArrayLike, u: ArrayLike, dt: float) -> FloatArray:
    """F = d x_{k+1} / d x_k (13x13, 14x14 with the turn) of :func:`moving_step`
    (3.19a, extended; module docstring), at the state x_k."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    F = np.eye(x.shape[0])
    F[:4, :4] -= (0.5 * dt) * omega_left(_relative_angular_velocity(x, u))
    # d/dw_o of -dt/2 Xi(r) (omega_c - R_c^0 w_o)
    F[:4, 10:13] = (0.5 * dt) * xi_left(x[:4]) @ _rotation_base_to_camera(u)
    F[_DV] = dt
    if _turning(x):  # d/dv and d/domega of dt omega [e_z]x v
        F[7:10, 7:10] += (dt * x[13]) * _EZ_CROSS
        F[7:10, 13] = dt * (_EZ_CROSS @ x[7:10])
    return F


def moving_noise_jacobian(x: ArrayLike, dt: float) -> FloatArray:
    """G = d x_{k+1} / d w (13x12) on [w_omega, w_v, a_v, a_w] (3.19b, extended):
    ``dt * blockdiag(1/2 Xi(r), E_3, E_3, E_3)``; constant turn: 14x13, a_omega last
    with ``dt`` on omega."""
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    G = np.zeros((n, n - 1))
    G[:4, :3] = (0.5 * dt) * xi_left(x[:4])
    G[4:, 3:] = dt * np.eye(n - 4)
    return G


def moving_process_noise(x: ArrayLike, dt: float, q_diag: ArrayLike,
                         nominal_dt: float) -> FloatArray:
    """``G Q_k G^T`` (13x13, 14x14 with the turn) over a step of ``dt`` [s] (3.22g,
    extended).

    ``q_diag`` (12; 13 with the turn): [w_omega (3) [(rad/s)^2], w_v (3) [(m/s)^2], a_v
    (3) [(m/s^2)^2], a_w (3) [(rad/s^2)^2], (a_omega [(rad/s^2)^2])], each the
    covariance per step of ``nominal_dt`` [s] of a white noise, scaled by ``nominal_dt /
    dt`` for a step of another length as the still model's Q (docs/estimator.md). G is
    block diagonal: built per block.
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    q = np.asarray(q_diag, dtype=float) * (nominal_dt / dt)
    if q.shape != (n - 1,):
        raise ValueError(f"q_diag needs {n - 1} entries for a state of {n}, got {q.shape}")
    G_r = (0.5 * dt) * xi_left(x[:4])
    Q = np.zeros((n, n))
    Q[:4, :4] = (G_r * q[:3]) @ G_r.T
    tail = np.arange(4, n)
    Q[tail, tail] = q[3:] * (dt * dt)
    return Q


def moving_output_jacobian(x: ArrayLike, rotation_camera_to_base: ArrayLike) -> FloatArray:
    """12x13 Jacobian of the output error [d_0^o (3), rotation vector in base (3),
    v_o (3), w_o (3)] w.r.t. x: :func:`.model.output_jacobian` (3.23) on the pose, the
    velocities (already in base) map identically; constant turn: 13x14, omega last."""
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    J = np.zeros((n - 1, n))
    J[:6, :7] = output_jacobian(x[:7], rotation_camera_to_base)
    J[6:, 7:] = np.eye(n - 7)
    return J


def moving_initial_state(y: ArrayLike, pose_covariance: ArrayLike,
                         linear_velocity_variance: float | ArrayLike,
                         angular_velocity_variance: float | ArrayLike,
                         turn_rate_variance: float | None = None
                         ) -> tuple[FloatArray, FloatArray]:
    """(x_0, P_0) from a measured pose y (7): the object at rest, ``v_o = w_o = 0``, with
    ``P_0 = blockdiag(pose_covariance (7x7), diag(s_v), diag(s_w))`` (s [(m/s)^2],
    [(rad/s)^2]: one for all axes or one per axis, 0 for an axis that stays 0); the
    velocities uncorrelated with the pose. With ``turn_rate_variance`` [(rad/s)^2] the
    constant-turn state (14): omega = 0 with that variance."""
    n = MOVING_STATE_DIM if turn_rate_variance is None else TURNING_STATE_DIM
    x = np.zeros(n)
    x[:7] = np.asarray(y, dtype=float)
    P = np.zeros((n, n))
    P[:7, :7] = np.asarray(pose_covariance, dtype=float)
    P[7:10, 7:10] = np.diag(np.broadcast_to(np.asarray(linear_velocity_variance, float), 3))
    P[10:13, 10:13] = np.diag(np.broadcast_to(np.asarray(angular_velocity_variance, float), 3))
    if turn_rate_variance is not None:
        P[13, 13] = float(turn_rate_variance)
    return x, P


def moving_measurement(x: FloatArray) -> FloatArray:
    """h(x) = C x = [r_c^o, d_c^o] (3.19c, extended): the pose part of the state."""
    return x[:7]


def moving_measurement_jacobian(x: FloatArray) -> FloatArray:
    """C = [E_7, 0] (7x13; 7x14 with the turn), constant."""
    return _TURNING_MEASUREMENT_JACOBIAN if _turning(x) else MOVING_MEASUREMENT_JACOBIAN


class MovingEKF(ExtendedKalmanFilter):
    """filterpy's EKF with this model's own state step: its ``predict`` propagates P with
    ``F`` (set per step to :func:`moving_transition_jacobian`) and ``Q``, and x with
    :meth:`predict_x`, the Euler step :func:`moving_step` over :attr:`dt`."""

    dt = 0.0  # [s] the step of the next predict

    def predict_x(self, u: FloatArray | float = 0) -> None:
        """x <- x + dt f(x, u) (3.17a) with the held input u (15)."""
        self.x = moving_step(self.x, u, self.dt)
