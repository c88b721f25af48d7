"""The pose ahead at constant velocity (``models.prediction``, issue 17)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models.errors import ModelError
from models.prediction import (
    PredictionError,
    left_jacobian_so3,
    predict_pose,
    predict_velocity,
    rotation_exp,
    turned_travel,
)
from models.rotations import homogeneous, rot_z


def _pose(rng: np.random.Generator) -> np.ndarray:
    return homogeneous(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3))


def _covariance(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(size=(12, 12)) * 1e-2
    return A @ A.T + 1e-6 * np.eye(12)


def test_a_linear_motion_is_exact() -> None:
    """w = 0: p + v tau, the orientation kept (exactly)."""
    H = _pose(np.random.default_rng(1))
    v = np.array([0.05, -0.03, 0.01])
    for tau in (0.1, 1.0, 2.5):
        out, _ = predict_pose(H, v, np.zeros(3), np.eye(12), tau)
        np.testing.assert_array_equal(out[:3, :3], H[:3, :3])
        np.testing.assert_allclose(out[:3, 3], H[:3, 3] + v * tau, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(out[3], [0.0, 0.0, 0.0, 1.0])


def test_a_rotation_turns_about_the_base_axis() -> None:
    """About base z at 0.2 rad/s for 2 s: R_z(0.4) R (left: the base frame); any axis:
    the rotation vector w tau (scipy), a proper rotation; position untouched when v = 0."""
    H = _pose(np.random.default_rng(2))
    out, _ = predict_pose(H, np.zeros(3), [0.0, 0.0, 0.2], np.eye(12), 2.0)
    np.testing.assert_allclose(out[:3, :3], rot_z(0.4) @ H[:3, :3], atol=1e-14)
    np.testing.assert_array_equal(out[:3, 3], H[:3, 3])
    w = np.array([0.3, -1.2, 0.7])
    out, _ = predict_pose(H, np.zeros(3), w, np.eye(12), 1.7)
    np.testing.assert_allclose(out[:3, :3], Rotation.from_rotvec(w * 1.7).as_matrix()
                               @ H[:3, :3], atol=1e-14)
    np.testing.assert_allclose(out[:3, :3].T @ out[:3, :3], np.eye(3), atol=1e-14)
    for a in (np.array([1e-9, 0.0, -2e-9]), np.array([0.0, 3.0, 0.0])):  # tiny, large
        np.testing.assert_allclose(rotation_exp(a), Rotation.from_rotvec(a).as_matrix(),
                                   atol=1e-15)


def test_the_covariance_grows_with_the_horizon_squared_along_the_velocities() -> None:
    """Only the velocities uncertain (and w = 0): the position variance is
    tau^2 var(v), the rotation's tau^2 var(w); with a pose variance as well it adds."""
    P = np.zeros((12, 12))
    P[6:9, 6:9] = np.diag([1e-4, 4e-4, 9e-4])
    P[9:, 9:] = 1e-3 * np.eye(3)
    H = np.eye(4)
    for tau in (0.5, 1.0, 2.0):
        _, cov = predict_pose(H, [0.05, 0.0, 0.0], np.zeros(3), P, tau)
        np.testing.assert_allclose(np.diag(cov), tau**2 * np.diag(P)[6:], rtol=1e-12)
    P[:6, :6] = 1e-6 * np.eye(6)
    _, c1 = predict_pose(H, np.zeros(3), np.zeros(3), P, 1.0)
    _, c2 = predict_pose(H, np.zeros(3), np.zeros(3), P, 2.0)
    np.testing.assert_allclose(c2 - P[:6, :6], 4.0 * (c1 - P[:6, :6]), rtol=1e-12)
    # the position-velocity correlation enters linearly: P_pv tau (twice)
    P[0, 6] = P[6, 0] = 5e-6
    _, c3 = predict_pose(H, np.zeros(3), np.zeros(3), P, 2.0)
    assert c3[0, 0] - c2[0, 0] == pytest.approx(2 * 2.0 * 5e-6, rel=1e-9)


def test_a_zero_horizon_returns_the_inputs() -> None:
    rng = np.random.default_rng(3)
    H, P = _pose(rng), _covariance(rng)
    out, cov = predict_pose(H, rng.normal(size=3), rng.normal(size=3), P, 0.0)
    np.testing.assert_array_equal(out, H)
    np.testing.assert_array_equal(cov, P[:6, :6])


def test_the_covariance_is_the_spread_of_sampled_errors() -> None:
    """Monte Carlo: errors drawn from P (rotation error left, in base), each sample
    predicted exactly; their covariance is J P J^T at a turn of 0.8 rad (|w| tau), where
    the small-turn J ([[E, 0, tau E, 0], [0, E, 0, tau E]]) is visibly off."""
    rng = np.random.default_rng(4)
    H = _pose(rng)
    v, w, tau = np.array([0.04, 0.01, 0.0]), np.array([0.0, 0.3, 0.5]), 1.4
    P = np.diag([1e-6] * 3 + [4e-4, 1e-4, 2e-5] + [1e-5] * 3 + [4e-3, 1e-4, 1e-4])
    n = 40000
    e = rng.multivariate_normal(np.zeros(12), P, n)
    R_pred, _ = predict_pose(H, v, w, P, tau)
    dR = Rotation.from_rotvec(e[:, 3:6])
    R_true = Rotation.from_rotvec((w + e[:, 9:]) * tau) * dR * Rotation.from_matrix(H[:3, :3])
    err_rot = (R_true * Rotation.from_matrix(R_pred[:3, :3]).inv()).as_rotvec()
    err_pos = e[:, :3] + tau * e[:, 6:9]
    empirical = np.cov(np.hstack((err_pos, err_rot)).T)
    _, cov = predict_pose(H, v, w, P, tau)
    scale = np.sqrt(np.outer(np.diag(empirical), np.diag(empirical)))
    assert np.abs((cov - empirical) / scale).max() < 0.04
    small = np.zeros((6, 12))
    small[:, :6] = np.eye(6)
    small[:, 6:] = tau * np.eye(6)
    assert np.abs((small @ P @ small.T - empirical) / scale).max() > 0.5  # 0.8
    # the left Jacobian: exp([a + e]x) = exp([J_l(a) e]x) exp([a]x) to first order
    a, h = w * tau, 1e-7
    for k, d in enumerate(np.eye(3)):
        lhs = (rotation_exp(a + h * d) @ rotation_exp(a).T - np.eye(3)) / h
        np.testing.assert_allclose([lhs[2, 1], lhs[0, 2], lhs[1, 0]],
                                   left_jacobian_so3(a)[:, k], atol=1e-6)


@pytest.mark.parametrize("horizon", [-0.1, float("nan"), float("inf"), "soon"])
def test_a_negative_or_non_finite_horizon_is_refused(horizon: object) -> None:
    with pytest.raises(PredictionError, match="horizon"):
        predict_pose(np.eye(4), np.zeros(3), np.zeros(3), np.eye(12), horizon)  # type: ignore[arg-type]
    assert issubclass(PredictionError, ModelError)


def test_bad_shapes_and_values_are_refused() -> None:
    ok = (np.eye(4), np.zeros(3), np.zeros(3), np.eye(12), 1.0)
    bad = [(0, np.eye(3)), (0, np.diag([2.0, 1.0, 1.0, 1.0])), (1, np.zeros(2)),
           (2, [0.0, np.nan, 0.0]), (3, np.eye(6)), (3, np.full((12, 12), np.inf))]
    for i, value in bad:
        args = list(ok)
        args[i] = value
        with pytest.raises(PredictionError):
            predict_pose(*args)


def test_a_constant_turn_follows_the_circle_exactly() -> None:
    """v turning at omega = |v| / r about base z: the origin runs on the circle of radius
    r (any horizon, several turns), v(tau) is v turned by omega tau; omega = 0 with the
    13x13 covariance is the straight line."""
    H = _pose(np.random.default_rng(5))
    speed, r = 0.03, 0.25
    v = np.array([speed, 0.0, 0.004])  # tangent to the circle about H + [0, r, 0]
    centre = H[:3, 3] + [0.0, r, 0.0]
    for tau in (0.3, 1.0, 7.0, 60.0):
        out, _ = predict_pose(H, v, np.zeros(3), np.eye(12), tau, turn_rate=speed / r)
        a = speed / r * tau
        np.testing.assert_allclose(out[:3, 3], centre + [r * np.sin(a), -r * np.cos(a),
                                                         0.004 * tau], atol=1e-12)
        np.testing.assert_allclose(predict_velocity(v, speed / r, tau),
                                   [speed * np.cos(a), speed * np.sin(a), 0.004], atol=1e-15)
        np.testing.assert_array_equal(out[:3, :3], H[:3, :3])  # w = 0: orientation kept
    line, _ = predict_pose(H, v, np.zeros(3), np.eye(12), 2.0)
    zero, _ = predict_pose(H, v, np.zeros(3), np.eye(13), 2.0, turn_rate=0.0)
    np.testing.assert_allclose(zero, line, atol=1e-15)
    tiny, _ = predict_pose(H, v, np.zeros(3), np.eye(12), 2.0, turn_rate=1e-9)
    np.testing.assert_allclose(tiny, line, atol=1e-12)  # the series near 0


def test_the_travel_jacobians_match_finite_differences() -> None:
    """d travel / d v = A and d travel / d omega (at omega tau = 0.6 and near 0)."""
    v = np.array([0.04, -0.02, 0.01])
    h = 1e-7
    for omega, tau in ((0.3, 2.0), (1e-6, 1.5), (-0.8, 1.2)):
        travel, A, d_omega = turned_travel(v, omega, tau)
        num_v = np.column_stack([(turned_travel(v + h * e, omega, tau)[0]
                                  - turned_travel(v - h * e, omega, tau)[0]) / (2 * h)
                                 for e in np.eye(3)])
        np.testing.assert_allclose(A, num_v, atol=1e-8)
        np.testing.assert_allclose(travel, A @ v, atol=1e-15)
        num_w = (turned_travel(v, omega + h, tau)[0]
                 - turned_travel(v, omega - h, tau)[0]) / (2 * h)
        np.testing.assert_allclose(d_omega, num_w, atol=1e-8)


def test_the_turn_rate_variance_spreads_the_predicted_position() -> None:
    """Monte Carlo over [pose, v, w, omega] (13), each sample predicted exactly: the
    position covariance is J P J^T; without the turn rate's row it is visibly smaller."""
    rng = np.random.default_rng(6)
    H = _pose(rng)
    v, omega, tau = np.array([0.05, 0.02, 0.0]), 0.2, 2.0
    P = np.diag([1e-6] * 3 + [1e-6] * 3 + [4e-6, 4e-6, 1e-8] + [1e-6] * 3 + [0.01])
    P[6, 12] = P[12, 6] = 5e-5  # v_x correlated with omega
    n = 40000
    e = rng.multivariate_normal(np.zeros(13), P, n)
    err = np.array([e[i, :3] + turned_travel(v + e[i, 6:9], omega + e[i, 12], tau)[0]
                    - turned_travel(v, omega, tau)[0] for i in range(n)])
    empirical = np.cov(err.T)
    _, cov = predict_pose(H, v, np.zeros(3), P, tau, turn_rate=omega)
    scale = np.sqrt(np.outer(np.diag(empirical), np.diag(empirical)))
    assert np.abs((cov[:3, :3] - empirical) / scale).max() < 0.06
    _, without = predict_pose(H, v, np.zeros(3), P[:12, :12], tau, turn_rate=omega)
    assert np.trace(without[:3, :3]) < 0.5 * np.trace(empirical)
    with pytest.raises(PredictionError, match="turn_rate"):
        predict_pose(H, v, np.zeros(3), P, tau, turn_rate=float("nan"))
