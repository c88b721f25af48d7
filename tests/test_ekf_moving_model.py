"""The constant-velocity process model of the object-pose EKF (issue 17,
``services/estimator/ekf/moving.py``): rate, Jacobians, noise, output map, integration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models.params import SCENARIO
from models.robot import Robot
from models.rotations import quat_align_sign, quat_from_axis_angle, quat_from_matrix
from services.estimator.ekf import output_jacobian
from services.estimator.ekf.moving import (
    MOVING_MEASUREMENT_JACOBIAN,
    moving_initial_state,
    moving_input,
    moving_measurement,
    moving_measurement_jacobian,
    moving_noise_jacobian,
    moving_output_jacobian,
    moving_process_noise,
    moving_state_rate,
    moving_step,
    moving_transition_jacobian,
)


def _exp(rotation_vector: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(rotation_vector).as_matrix()


def _state(H0c: np.ndarray, H0o: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """x = [quat(R_c^o), d_0^o - d_0^c, v_o, w_o] of a camera and an object pose."""
    R_co = H0c[:3, :3].T @ H0o[:3, :3]
    return np.concatenate((quat_from_matrix(R_co), H0o[:3, 3] - H0c[:3, 3], v, w))


def _random_state_and_input(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    x = np.concatenate((quat_from_axis_angle(rng.normal(size=3), 2.0), rng.normal(size=3),
                        rng.normal(size=3), rng.normal(size=3)))
    u = moving_input(rng.normal(size=6), _exp(rng.normal(size=3)))
    return x, u


def test_state_rate_matches_a_moving_camera_and_a_moving_object() -> None:
    """f(x, u) is d/dt of [r_c^o, d_c^o, v_o, w_o] for an arm on a joint motion and an
    object turning at w_o about its origin while moving at v_o (both constant, base)."""
    robot = Robot()
    q0 = np.asarray(SCENARIO.q0_a)
    amp = np.deg2rad([10, 8, 10, 12, 10, 15, 20])
    om = 2.0 * np.array([1.1, 1.3, 0.9, 1.7, 1.2, 2.0, 1.5])
    v, w = np.array([0.05, -0.02, 0.01]), np.array([0.1, -0.3, 0.4])
    H0o_0 = robot.fk(q0, "camera") @ np.array([[1, 0, 0, 0.02], [0, -1, 0, -0.03],
                                                [0, 0, -1, 0.4], [0, 0, 0, 1.0]])

    def joint(t: float) -> tuple[np.ndarray, np.ndarray]:
        return q0 + amp * np.sin(om * t), amp * om * np.cos(om * t)

    def x_true(t: float) -> np.ndarray:
        H0o = np.eye(4)
        H0o[:3, :3] = _exp(w * t) @ H0o_0[:3, :3]
        H0o[:3, 3] = H0o_0[:3, 3] + v * t
        return _state(robot.fk(joint(t)[0], "camera"), H0o, v, w)

    h = 1e-6
    for t in (0.1, 0.45, 0.9):
        q, qd = joint(t)
        H0c = robot.fk(q, "camera")
        twist = robot.jacobian(q, "camera") @ qd
        u = moving_input(np.concatenate((H0c[:3, :3].T @ twist[3:], twist[:3])), H0c[:3, :3])
        x = x_true(t)
        xp, xm = x_true(t + h), x_true(t - h)
        xp[:4], xm[:4] = quat_align_sign(xp[:4], x[:4]), quat_align_sign(xm[:4], x[:4])
        numeric = (xp - xm) / (2 * h)
        np.testing.assert_allclose(moving_state_rate(x, u), numeric, atol=1e-6)
        # without the object's rate the rotation is off by 1/2 |w| ~ 0.25/s
        still = moving_state_rate(np.concatenate((x[:7], np.zeros(6))), u)
        assert np.abs(still[:4] - numeric[:4]).max() > 0.05


def _numeric_jacobians(x: np.ndarray, u: np.ndarray, dt: float,
                       h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of one Euler step w.r.t. x and the noise [w_omega, w_v
    (u_true = u - w), a_v, a_w(, a_omega)] (the accelerations act on x[7:])."""
    n = x.shape[0]

    def step(xx: np.ndarray, noise: np.ndarray) -> np.ndarray:
        uu = u.copy()
        uu[:6] -= noise[:6]
        out = moving_step(xx, uu, dt)
        out[7:] += dt * noise[6:]
        return out

    zero = np.zeros(n - 1)
    num_x = np.column_stack([(step(x + h * e, zero) - step(x - h * e, zero)) / (2 * h)
                             for e in np.eye(n)])
    num_w = np.column_stack([(step(x, h * e) - step(x, -h * e)) / (2 * h)
                             for e in np.eye(n - 1)])
    return num_x, num_w


def _check_jacobians(x: np.ndarray, u: np.ndarray, dt: float,
                     rng: np.random.Generator) -> np.ndarray:
    """F and G against finite differences, Q = G diag(q nominal/dt) G^T over a step
    twice the nominal one; returns F."""
    num_x, num_w = _numeric_jacobians(x, u, dt)
    F = moving_transition_jacobian(x, u, dt)
    np.testing.assert_allclose(F, num_x, atol=1e-9)
    np.testing.assert_allclose(moving_noise_jacobian(x, dt), num_w, atol=1e-9)
    q = rng.uniform(0.1, 2.0, x.shape[0] - 1)
    Q = moving_process_noise(x, 2 * dt, q, dt)
    G2 = moving_noise_jacobian(x, 2 * dt)
    np.testing.assert_allclose(Q, G2 @ np.diag(q * 0.5) @ G2.T, atol=1e-18)
    return F


def test_transition_and_noise_jacobians_match_finite_differences() -> None:
    """F = dx_{k+1}/dx_k (not linear in x: the w_o r term) and G = dx_{k+1}/dw over
    [w_omega, w_v (u_true = u - w), a_v, a_w]; Q = G diag(q nominal/dt) G^T."""
    rng = np.random.default_rng(11)
    dt = 1e-3
    for _ in range(3):
        x, u = _random_state_and_input(rng)
        F = _check_jacobians(x, u, dt, rng)
        assert np.abs(F[:4, 10:]).max() > 1e-4  # the rotation depends on w_o


def test_output_and_measurement_maps() -> None:
    """Output Jacobian 12x13: the still model's on the pose, identity on the velocities;
    the measurement is the pose part, C = [E_7, 0]."""
    rng = np.random.default_rng(12)
    x, _ = _random_state_and_input(rng)
    R0c = _exp(rng.normal(size=3))
    J = moving_output_jacobian(x, R0c)
    expected = np.zeros((12, 13))
    expected[:6, :7] = output_jacobian(x[:7], R0c)
    expected[6:, 7:] = np.eye(6)
    np.testing.assert_array_equal(J, expected)
    np.testing.assert_array_equal(moving_measurement(x), MOVING_MEASUREMENT_JACOBIAN @ x)
    x0, P0 = moving_initial_state(x[:7], 2.0 * np.eye(7), 0.01, 0.09)
    np.testing.assert_array_equal(x0[7:], 0.0)
    np.testing.assert_array_equal(np.diag(P0), [2.0] * 7 + [0.01] * 3 + [0.09] * 3)


@pytest.mark.parametrize("hold", ["average", "zoh"])
def test_euler_steps_converge_to_the_exact_constant_motion(hold: str) -> None:
    """Camera and object each at a constant twist (camera: omega_c in its frame, v_c in
    base; object: w_o, v_o in base) have a closed-form relative pose. 2 s of Euler steps
    (renormalised, as the filter) reach it: with the mean input over a step (the
    filter's default, R_c^0 averaged too) to second order in the step (4e-8 at 1 ms),
    with the zero-order hold to first order; the position is exact (d is linear in t)."""
    omega_c, v_c = np.array([0.3, -0.5, 0.2]), np.array([0.1, 0.05, -0.08])
    w_o, v_o = np.array([0.0, 0.1, 0.25]), np.array([0.04, -0.03, 0.0])
    R0c_0, p_c0 = _exp(np.array([2.0, 0.4, -0.3])), np.array([0.5, 0.1, 0.6])
    R0o_0, p_o0 = _exp(np.array([-0.2, 2.9, 0.1])), np.array([0.6, -0.1, 0.1])

    def camera(t: float) -> tuple[np.ndarray, np.ndarray]:
        H = np.eye(4)
        H[:3, :3] = R0c_0 @ _exp(omega_c * t)
        H[:3, 3] = p_c0 + v_c * t
        return H, moving_input(np.concatenate((omega_c, v_c)), H[:3, :3])

    def exact(t: float) -> np.ndarray:
        H0o = np.eye(4)
        H0o[:3, :3] = _exp(w_o * t) @ R0o_0
        H0o[:3, 3] = p_o0 + v_o * t
        return _state(camera(t)[0], H0o, v_o, w_o)

    errors = []
    for dt in (2e-3, 1e-3):
        x = exact(0.0)
        n = int(round(2.0 / dt))
        for k in range(n):
            u0, u1 = camera(k * dt)[1], camera((k + 1) * dt)[1]
            x = moving_step(x, 0.5 * (u0 + u1) if hold == "average" else u0, dt)
            x[:4] /= np.linalg.norm(x[:4])
        ref = exact(n * dt)
        np.testing.assert_allclose(x[4:], ref[4:], atol=1e-12)
        errors.append(np.abs(quat_align_sign(x[:4], ref[:4]) - ref[:4]).max())
    if hold == "average":  # second order: 4e-8 at 1 ms
        assert errors[1] < 1e-7 and 3.6 < errors[0] / errors[1] < 4.4
    else:  # first order: 3.4e-5 at 1 ms
        assert errors[1] < 5e-5 and 1.8 < errors[0] / errors[1] < 2.2


def _turning_state_and_input(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    x, u = _random_state_and_input(rng)
    return np.concatenate((x, [rng.normal()])), u


def test_the_constant_turn_jacobians_match_finite_differences() -> None:
    """The 14-state model: F (with d v_dot / d v = omega [e_z]x and d v_dot / d omega =
    e_z x v), G on [w_omega, w_v, a_v, a_w, a_omega] and Q = G diag(q nominal/dt) G^T;
    the 13 first entries of the rate are the constant-velocity model's but for v_dot."""
    rng = np.random.default_rng(13)
    dt = 1e-3
    for _ in range(3):
        x, u = _turning_state_and_input(rng)
        F = _check_jacobians(x, u, dt, rng)
        assert np.abs(F[7:9, 13]).max() > 1e-4  # v turns with omega
        f, f13 = moving_state_rate(x, u), moving_state_rate(x[:13], u)
        np.testing.assert_array_equal(f[:7], f13[:7])
        np.testing.assert_allclose(f[7:10], x[13] * np.array([-x[8], x[7], 0.0]), atol=1e-15)
        assert f[13] == 0.0 and not f13[7:].any()
        with pytest.raises(ValueError, match="q_diag"):
            moving_process_noise(x, dt, np.ones(12), dt)


def test_the_constant_turn_output_and_initial_state() -> None:
    """Output Jacobian 13x14 (omega maps to itself), C = [E_7, 0] (7x14), x_0 at rest with
    omega = 0 and its variance."""
    rng = np.random.default_rng(14)
    x, _ = _turning_state_and_input(rng)
    R0c = _exp(rng.normal(size=3))
    J = moving_output_jacobian(x, R0c)
    assert J.shape == (13, 14)
    np.testing.assert_array_equal(J[:12, :13], moving_output_jacobian(x[:13], R0c))
    assert J[12, 13] == 1.0 and not J[12, :13].any() and not J[:12, 13].any()
    np.testing.assert_array_equal(moving_measurement_jacobian(x) @ x, x[:7])
    x0, P0 = moving_initial_state(x[:7], 2.0 * np.eye(7), 0.01, 0.09, 0.25)
    assert x0.shape == (14,) and not x0[7:].any()
    np.testing.assert_array_equal(np.diag(P0), [2.0] * 7 + [0.01] * 3 + [0.09] * 3 + [0.25])


def test_euler_steps_of_the_constant_turn_converge_to_the_circle() -> None:
    """A still camera and an object translated along a circle (radius 0.25 m, 3 cm/s:
    the benchmark's circular): 10 s of Euler steps of the 14-state model reach the exact
    circle to first order in the step; the constant-velocity model leaves it (its
    straight line ends more than 0.1 m from the arc's end)."""
    R0c = _exp(np.array([2.0, 0.4, -0.3]))
    u = moving_input(np.zeros(6), R0c)
    speed, r = 0.03, 0.25
    omega = speed / r
    p0 = np.array([0.6, -0.1, 0.1])

    def exact(t: float) -> np.ndarray:
        a = omega * t
        return p0 + [r * np.sin(a), r * (1.0 - np.cos(a)), 0.0]

    x0 = np.concatenate(([1.0, 0.0, 0.0, 0.0], p0, [speed, 0.0, 0.0], np.zeros(3), [omega]))
    errors = []
    for dt in (2e-3, 1e-3):
        x = x0.copy()
        for _ in range(int(round(10.0 / dt))):
            x = moving_step(x, u, dt)
        errors.append(np.linalg.norm(x[4:7] - exact(10.0)))
    assert errors[1] < 2e-4 and 1.8 < errors[0] / errors[1] < 2.2
    line = x0[:13].copy()
    for _ in range(10000):
        line = moving_step(line, u, 1e-3)
    assert np.linalg.norm(line[4:7] - exact(10.0)) > 0.1
