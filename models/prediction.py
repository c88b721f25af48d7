"""The object's pose ahead at constant velocity (issue 17), with its covariance.

The constant-velocity estimator (``services.estimator.ekf.moving``) publishes the
object's pose H_0^o, its twist in the base frame (linear velocity v of the object's
origin [m/s], angular velocity w [rad/s]) and their joint 12x12 covariance over
``[position (3), rotation error (3), v (3), w (3)]``, the rotation error a small
rotation vector in the base frame (``R_true = exp([dphi]x) R``), as
``schemas.perception.ObjectPoseEstimate``. Its model, v and w constant (3.16 extended:
``v_dot = w_dot = 0``), integrates in closed form over a horizon tau >= 0::

    p(tau) = p + v tau,         R(tau) = exp([w tau]x) R          (Rodrigues)

and, to first order in the errors (dp, dphi, dv, dw)::

    dp(tau)   = dp + tau dv
    dphi(tau) = exp([w tau]x) dphi + tau J_l(w tau) dw

with ``J_l`` the left Jacobian of SO(3) (``exp([a + e]x) = exp([J_l(a) e]x) exp([a]x)``
to first order in e). So the covariance of the predicted pose is ``J P J^T`` with::

    J = [ E_3   0                tau E_3   0                  ]
        [ 0     exp([w tau]x)    0         tau J_l(w tau)     ]

which for a small turn ``|w| tau -> 0`` is ``[[E_3, 0, tau E_3, 0], [0, E_3, 0, tau
E_3]]``: the covariance grows with tau^2 along the velocities' variance.

**Constant turn** (the estimator's ``constant_turn`` model, issue 17): the velocity of
the origin turns about the base z axis at a turn rate omega [rad/s] (an arc, a
turntable), ``v_dot = omega e_z x v``, independent of the object's own rotation w (on
the circular task the support is translated along the arc: w = 0, omega = v / r).
Then ``v(tau) = R_z(omega tau) v`` and::

    p(tau) = p + A(omega, tau) v,   A = tau [[S, -C, 0], [C, S, 0], [0, 0, 1]]

with ``S = sin(th)/th``, ``C = (1 - cos th)/th``, ``th = omega tau`` (omega = 0: A =
tau E_3, the straight line). The covariance then runs over 13 entries, the 12 above
and omega last, and J gets ``A`` for dv and ``dA/domega v`` for domega in its position
rows. Pure: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.errors import ModelError

__all__ = ["PredictionError", "left_jacobian_so3", "predict_pose", "predict_velocity",
           "rotation_exp", "turned_travel"]

FloatArray = NDArray[np.float64]

_E3 = np.eye(3)
_SMALL_ANGLE = 1e-6  # [rad] below it the series of the Rodrigues coefficients


class PredictionError(ModelError):
    """Bad input to a prediction: a wrong shape, a non-finite value, a negative horizon."""


def _skew(a: FloatArray) -> FloatArray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def rotation_exp(rotation_vector: ArrayLike) -> FloatArray:
    """exp([a]x) (3x3) of a rotation vector a [rad] (Rodrigues):
    ``E + sin(t)/t [a]x + (1 - cos t)/t^2 [a]x^2``, t = |a|."""
    a = np.asarray(rotation_vector, dtype=float).reshape(3)
    t = float(np.linalg.norm(a))
    K = _skew(a)
    if t < _SMALL_ANGLE:
        s, c = 1.0 - t * t / 6.0, 0.5 - t * t / 24.0
    else:
        s, c = math.sin(t) / t, (1.0 - math.cos(t)) / (t * t)
    return _E3 + s * K + c * (K @ K)


def left_jacobian_so3(rotation_vector: ArrayLike) -> FloatArray:
    """J_l(a) (3x3) with ``exp([a + e]x) = exp([J_l(a) e]x) exp([a]x)`` to first order in
    e: ``E + (1 - cos t)/t^2 [a]x + (t - sin t)/t^3 [a]x^2``, t = |a| [rad]."""
    a = np.asarray(rotation_vector, dtype=float).reshape(3)
    t = float(np.linalg.norm(a))
    K = _skew(a)
    if t < _SMALL_ANGLE:
        c1, c2 = 0.5 - t * t / 24.0, 1.0 / 6.0 - t * t / 120.0
    else:
        c1, c2 = (1.0 - math.cos(t)) / (t * t), (t - math.sin(t)) / (t ** 3)
    return _E3 + c1 * K + c2 * (K @ K)


def _arc_coefficients(th: float) -> tuple[float, float, float, float]:
    """(S, C, dS/dth, dC/dth) of the module docstring at th [rad] (series near 0)."""
    if abs(th) < 1e-4:
        t2 = th * th
        return (1.0 - t2 / 6.0, th / 2.0 - th * t2 / 24.0, -th / 3.0 + th * t2 / 30.0,
                0.5 - t2 / 8.0)
    s, c = math.sin(th), math.cos(th)
    return (s / th, (1.0 - c) / th, (th * c - s) / (th * th),
            (th * s - (1.0 - c)) / (th * th))


def turned_travel(linear_velocity: ArrayLike, turn_rate: float, horizon_s: float
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The origin's travel over ``horizon_s`` [s] under a constant turn (module
    docstring): (``A v`` [m], ``A`` (3x3) = d travel / d v, d travel / d omega
    [m s/rad]), for v [m/s] (base) and omega [rad/s] about the base z axis."""
    v = np.asarray(linear_velocity, dtype=float).reshape(3)
    tau, w = float(horizon_s), float(turn_rate)
    S, C, dS, dC = _arc_coefficients(w * tau)
    A = tau * np.array([[S, -C, 0.0], [C, S, 0.0], [0.0, 0.0, 1.0]])
    dA = (tau * tau) * np.array([[dS, -dC, 0.0], [dC, dS, 0.0], [0.0, 0.0, 0.0]])
    return A @ v, A, dA @ v


def predict_velocity(linear_velocity: ArrayLike, turn_rate: float,
                     horizon_s: float) -> FloatArray:
    """v(tau) = R_z(omega tau) v [m/s] (base): the velocity ``horizon_s`` [s] ahead under a
    constant turn of ``turn_rate`` [rad/s] (0: v itself)."""
    v = np.asarray(linear_velocity, dtype=float).reshape(3)
    th = float(turn_rate) * float(horizon_s)
    c, s = math.cos(th), math.sin(th)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _array(value: ArrayLike, shape: tuple[int, ...], name: str) -> FloatArray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise PredictionError(f"{name} is not numeric: {exc}") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise PredictionError(f"{name} must be finite of shape {shape}, got {a.shape}")
    return a


def predict_pose(transform_object_to_base: ArrayLike, linear_velocity: ArrayLike,
                 angular_velocity: ArrayLike, motion_covariance: ArrayLike,
                 horizon_s: float, turn_rate: float = 0.0) -> tuple[FloatArray, FloatArray]:
    """The pose ``horizon_s`` [s] ahead at constant velocity (or constant turn) and its
    6x6 covariance.

    Args:
        transform_object_to_base: H_0^o (4x4, rigid) now.
        linear_velocity: v [m/s] of the object's origin, base frame.
        angular_velocity: w [rad/s], base frame.
        motion_covariance: 12x12 over [position [m], rotation error [rad] (base),
            v, w] (``ObjectPoseEstimate.motion_covariance_matrix()``), or 13x13 with the
            turn rate last (``ObjectPoseEstimate.turn_motion_covariance_matrix()``;
            with 12x12 the turn rate counts as exact).
        horizon_s: tau >= 0 [s] (a pose behind is the estimator's, not a prediction).
        turn_rate: omega [rad/s] about the base z axis at which v turns (module
            docstring; 0: constant velocity).

    Returns:
        (H_0^o(tau) (4x4), covariance (6x6) over [position, rotation error in base]),
        module docstring. At tau = 0: the inputs (the pose, the top-left 6x6).

    Raises:
        PredictionError: a negative or non-finite horizon, a wrong shape, a non-finite
        value, a transform that is not rigid.
    """
    try:
        tau = float(horizon_s)
    except (TypeError, ValueError) as exc:
        raise PredictionError(f"horizon_s is not a number: {exc}") from None
    if not math.isfinite(tau) or tau < 0.0:
        raise PredictionError(f"horizon_s must be finite and >= 0 [s], got {horizon_s}")
    H = _array(transform_object_to_base, (4, 4), "transform_object_to_base")
    R = H[:3, :3]
    if (np.abs(R.T @ R - _E3).max() > 1e-6 or np.linalg.det(R) < 0.0
            or np.abs(H[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9):
        raise PredictionError("transform_object_to_base is not a rigid transform")
    v = _array(linear_velocity, (3,), "linear_velocity")
    w = _array(angular_velocity, (3,), "angular_velocity")
    n = np.shape(motion_covariance)[0] if np.ndim(motion_covariance) == 2 else 12
    P = _array(motion_covariance, (13, 13) if n == 13 else (12, 12), "motion_covariance")
    omega = float(turn_rate)
    if not math.isfinite(omega):
        raise PredictionError(f"turn_rate must be finite [rad/s], got {turn_rate}")
    turn = w * tau  # [rad]
    exp_turn = rotation_exp(turn)
    out = np.eye(4)
    out[:3, :3] = exp_turn @ R
    J = np.zeros((6, P.shape[0]))
    if omega == 0.0 and P.shape[0] == 12:  # the straight line, exactly
        out[:3, 3] = H[:3, 3] + v * tau
        J[:3, 6:9] = tau * _E3
    else:
        travel, A, d_travel = turned_travel(v, omega, tau)
        out[:3, 3] = H[:3, 3] + travel
        J[:3, 6:9] = A
        if P.shape[0] == 13:
            J[:3, 12] = d_travel
    J[:3, :3] = _E3
    J[3:, 3:6] = exp_turn
    J[3:, 9:12] = tau * left_jacobian_so3(turn)
    cov = J @ P @ J.T
    return out, 0.5 * (cov + cov.T)
