"""Flexible joints (2.15)-(2.19): the motor-side model of services.sim.flexible coupled
with the rigid link dynamics of models.robot (semi-implicit Euler at dt = 1 ms, the
same zero-order hold of the joint torque that PyBullet applies). No PyBullet here."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from models.params import ARM_CONTROL, LIMITS, SCENARIO
from models.robot import Robot
from services.sim.flexible import (
    JOINT_STIFFNESS,
    N_JOINTS,
    FlexibleJointError,
    FlexibleJoints,
)

DT = 1e-3  # [s] physics step
Q0 = np.asarray(SCENARIO.q0_a)
TAU_MAX = np.asarray(LIMITS.tau_max)
K0, K1 = ARM_CONTROL.k0[0], ARM_CONTROL.k1[0]  # Table A.6


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def _poses() -> list[np.ndarray]:
    rng = np.random.default_rng(20260317)
    q_max = np.asarray(LIMITS.q_max)
    return [Q0, np.asarray(SCENARIO.q0_b), *rng.uniform(-0.9 * q_max, 0.9 * q_max, (4, 7))]


def _link_step(robot: Robot, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, dt: float):
    """Semi-implicit Euler of (2.17a) with tau held over the step."""
    qd = qd + dt * robot.forward_dynamics(q, qd, tau)
    return q + dt * qd, qd


def _pd_tau_d(robot: Robot, fj: FlexibleJoints, q, qd, q_ref) -> np.ndarray:
    """Computed torque (5.1)-(5.2) without integral action, on the model (2.19)."""
    inertia = robot.mass_matrix(q) + np.diag(fj.modified_inertia)
    return inertia @ (-K0 * (q - q_ref) - K1 * qd) + robot.gravity(q)


# ------------------------------------------------------------------ basic model
def test_parameters_and_damping() -> None:
    fj = FlexibleJoints()
    np.testing.assert_allclose(fj.stiffness, JOINT_STIFFNESS)
    np.testing.assert_allclose(
        fj.modified_inertia,
        np.asarray(ARM_CONTROL.rotor_inertia_b) / (1.0 + np.asarray(ARM_CONTROL.k_tau)),
    )
    zeta = fj.damping_ratio()
    assert np.all((zeta > 0.6) & (zeta < 1.0)), zeta


def test_exact_step_matches_ode_of_2_16_with_2_18() -> None:
    """One 1 ms step equals a tight ODE solve of B thetadd = tau_m - K (theta - q), with
    tau_m written literally as (2.18), while the link moves at constant qd."""
    fj = FlexibleJoints()
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, 7)
    qd = rng.uniform(-0.5, 0.5, 7)
    tau_d = rng.uniform(-20, 20, 7)
    fj.reset(q, tau_s=rng.uniform(-20, 20, 7), qd=qd + rng.uniform(-0.1, 0.1, 7))
    th0, thd0 = fj.theta.copy(), fj.theta_dot.copy()
    K, B = fj.stiffness, fj.rotor_inertia

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        th, thd = x[:7], x[7:]
        qt = q + qd * t
        tau_s = K * (th - qt)
        tau_s_dot = K * (thd - qd)
        tau_m = tau_d - fj.k_tau * (tau_s - tau_d) - fj.eps * fj.d_tau * tau_s_dot
        return np.concatenate([thd, (tau_m - tau_s) / B])

    ref = solve_ivp(rhs, (0.0, DT), np.concatenate([th0, thd0]), rtol=1e-12, atol=1e-14)
    tau_s = fj.step(q, qd, tau_d, DT)
    np.testing.assert_allclose(tau_s, K * (th0 - q))
    expected_tau_m = tau_d - fj.k_tau * (tau_s - tau_d) - fj.eps * fj.d_tau * K * (thd0 - qd)
    np.testing.assert_allclose(fj.tau_m, expected_tau_m)
    np.testing.assert_allclose(fj.theta, ref.y[:7, -1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(fj.theta_dot, ref.y[7:, -1], rtol=0, atol=1e-7)


# ------------------------------------------------------------------ (a) static
def test_static_hold_converges_to_gravity(robot: Robot) -> None:
    """Link held at q0, tau_d = g(q0), motors start undeflected (theta = q): the spring
    torque converges to g(q0) and theta - q to K^-1 g(q0)."""
    fj = FlexibleJoints()
    g = robot.gravity(Q0)
    assert np.linalg.norm(g) > 10.0  # a pose that actually loads the joints
    fj.reset(Q0)
    for _ in range(600):
        tau_s = fj.step(Q0, np.zeros(7), g, DT)
    np.testing.assert_allclose(tau_s, g, rtol=0, atol=1e-6 * np.abs(g).max())
    np.testing.assert_allclose(fj.theta - Q0, g / fj.stiffness, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fj.deflection(), g / fj.stiffness, rtol=0, atol=1e-9)


def test_static_free_links_settle_at_gravity_load(robot: Robot) -> None:
    """Free links under computed torque around q0, motors start undeflected: the arm
    sags, recovers, and ends with tau_s = g(q0), theta - q0 = K^-1 g(q0)."""
    fj = FlexibleJoints()
    fj.reset(Q0)
    q, qd = Q0.copy(), np.zeros(7)
    for _ in range(5000):
        tau_d = _pd_tau_d(robot, fj, q, qd, Q0)
        tau_s = fj.step(q, qd, tau_d, DT)
        q, qd = _link_step(robot, q, qd, tau_s, DT)
    g = robot.gravity(Q0)
    np.testing.assert_allclose(q, Q0, atol=1e-6)
    np.testing.assert_allclose(tau_s, g, atol=1e-3)
    np.testing.assert_allclose(fj.theta - q, g / fj.stiffness, atol=1e-7)


def test_reset_with_static_deflection_is_an_equilibrium(robot: Robot) -> None:
    fj = FlexibleJoints()
    g = robot.gravity(Q0)
    fj.reset(Q0, tau_s=g)
    q, qd = Q0.copy(), np.zeros(7)
    for _ in range(200):
        tau_s = fj.step(q, qd, robot.gravity(q), DT)
        q, qd = _link_step(robot, q, qd, tau_s, DT)
    np.testing.assert_allclose(q, Q0, atol=1e-10)
    np.testing.assert_allclose(tau_s, g, atol=1e-8)


# ------------------------------------------------------- (b) closed loop ~ (2.19)
def test_slow_motion_follows_modified_inertia_model(robot: Robot) -> None:
    """tau_d = g(q) + a sin(w t), f = 0.5 Hz, one period (2 s), from rest at q0.

    Three link responses: flexible joints + (2.18) (the model under test), (2.19) (rigid
    with D + (E + K_tau)^-1 B), and the rigid robot with D alone. Tolerance: the
    flexible response stays within 25 % of each joint's excursion (+ 1 mrad) of (2.19)
    (the residual is the first-order singular-perturbation error, plus the 1 ms
    discretisation; measured: at most 19 %, joints 6-7), and is at least 10x closer to
    (2.19) than to the rigid robot without rotor inertia (measured: >= 30x).
    """
    fj = FlexibleJoints()
    b_mod = np.diag(fj.modified_inertia)
    w = 2 * np.pi * 0.5
    amp = 0.05 * np.diag(robot.mass_matrix(Q0) + b_mod)  # ~0.05 rad/s^2 per joint

    def tau_d(t: float, q: np.ndarray) -> np.ndarray:
        return robot.gravity(q) + amp * np.sin(w * t)

    fj.reset(Q0, tau_s=robot.gravity(Q0))
    q, qd = Q0.copy(), np.zeros(7)
    qa, qda = Q0.copy(), np.zeros(7)  # (2.19)
    qb, qdb = Q0.copy(), np.zeros(7)  # rigid, D only
    err_219, err_rigid, excursion = np.zeros(7), np.zeros(7), np.zeros(7)
    for k in range(2000):
        t = k * DT
        tau_s = fj.step(q, qd, tau_d(t, q), DT)
        q, qd = _link_step(robot, q, qd, tau_s, DT)
        qdd_a = np.linalg.solve(
            robot.mass_matrix(qa) + b_mod,
            tau_d(t, qa) - robot.coriolis(qa, qda) - robot.gravity(qa),
        )
        qda = qda + DT * qdd_a
        qa = qa + DT * qda
        qb, qdb = _link_step(robot, qb, qdb, tau_d(t, qb), DT)
        err_219 = np.maximum(err_219, np.abs(q - qa))
        err_rigid = np.maximum(err_rigid, np.abs(q - qb))
        excursion = np.maximum(excursion, np.abs(q - Q0))
    assert np.all(excursion > 0.005), excursion  # every joint really moved
    assert np.all(err_219 <= 0.25 * excursion + 1e-3), (err_219, excursion)
    assert np.all(err_219 <= 0.1 * err_rigid), (err_219, err_rigid)


# ----------------------------------------------------------------- (c) stability
@pytest.mark.parametrize("joint", range(N_JOINTS))
def test_torque_step_decays_link_held(joint: int) -> None:
    """A step in tau_d of 10 % of tau_max on one joint: tau_s - tau_d decays
    monotonically window by window (50 ms) to < 1e-6 of the step; no joint grows."""
    fj = FlexibleJoints()
    fj.reset(Q0)
    tau_d = np.zeros(7)
    tau_d[joint] = 0.1 * TAU_MAX[joint]
    errs = []
    for _ in range(500):
        tau_s = fj.step(Q0, np.zeros(7), tau_d, DT)
        errs.append(np.abs(tau_s - tau_d))
    errs = np.asarray(errs)
    windows = errs[:, joint].reshape(10, 50).max(axis=1)
    assert np.all(np.diff(windows) <= 1e-12), windows
    assert windows[-1] < 1e-6 * tau_d[joint]
    assert errs[:, joint].max() <= tau_d[joint] * (1 + 1e-12)  # never beyond the step
    others = np.delete(errs, joint, axis=1)
    assert np.all(others < 1e-12)


def test_motor_side_alone_is_stable_for_large_steps() -> None:
    """The exact discretisation keeps the motor side stable even at dt = 20 ms."""
    fj = FlexibleJoints()
    fj.reset(Q0)
    tau_d = 0.1 * TAU_MAX
    for _ in range(100):
        tau_s = fj.step(Q0, np.zeros(7), tau_d, 0.02)
    np.testing.assert_allclose(tau_s, tau_d, rtol=1e-9)


def _closed_loop_map(robot: Robot, x: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    fj = FlexibleJoints()
    q, qd = x[:7], x[7:14]
    fj.theta, fj.theta_dot = x[14:21].copy(), x[21:].copy()
    tau_s = fj.step(q, qd, _pd_tau_d(robot, fj, q, qd, q_ref), DT)
    q, qd = _link_step(robot, q, qd, tau_s, DT)
    return np.concatenate([q, qd, fj.theta, fj.theta_dot])


@pytest.mark.parametrize("pose", range(6))
def test_coupled_discrete_loop_contracts(robot: Robot, pose: int) -> None:
    """Linearise the full 28-state discrete loop (links + motors + computed torque) at
    dt = 1 ms about the equilibrium: spectral radius < 1 (measured: <= 0.988)."""
    q0 = _poses()[pose]
    fj = FlexibleJoints()
    x0 = np.concatenate([q0, np.zeros(7), q0 + robot.gravity(q0) / fj.stiffness, np.zeros(7)])
    np.testing.assert_allclose(_closed_loop_map(robot, x0, q0), x0, atol=1e-12)
    h = 1e-7
    jac = np.empty((28, 28))
    for j in range(28):
        dx = np.zeros(28)
        dx[j] = h
        jac[:, j] = _closed_loop_map(robot, x0 + dx, q0) - _closed_loop_map(robot, x0 - dx, q0)
        jac[:, j] /= 2 * h
    rho = np.abs(np.linalg.eigvals(jac)).max()
    assert rho < 0.995, rho


def test_torque_step_with_free_links_settles(robot: Robot) -> None:
    """Free links under computed torque, a 10 % tau_max disturbance step on every joint:
    the deviation from the final state shrinks by orders of magnitude, never grows."""
    fj = FlexibleJoints()
    fj.reset(Q0, tau_s=robot.gravity(Q0))
    q, qd = Q0.copy(), np.zeros(7)
    dist = 0.1 * TAU_MAX
    hist = []
    for _ in range(3000):
        tau_d = _pd_tau_d(robot, fj, q, qd, Q0) + dist
        tau_s = fj.step(q, qd, tau_d, DT)
        q, qd = _link_step(robot, q, qd, tau_s, DT)
        hist.append(np.concatenate([q, qd, tau_s - tau_d]))
    hist = np.asarray(hist)
    dev = np.abs(hist - hist[-1]).max(axis=1)
    windows = dev[:2900].reshape(29, 100).max(axis=1)
    assert np.all(np.isfinite(hist))
    assert np.all(np.diff(windows[1:]) <= 1e-9), windows
    assert windows[-1] < 1e-3 * windows[0]


# ---------------------------------------------------------------- (d) bad input
@pytest.mark.parametrize(
    "args",
    [
        (np.full(7, np.nan), np.zeros(7), np.zeros(7), DT),
        (np.zeros(7), np.array([0, 0, np.inf, 0, 0, 0, 0.0]), np.zeros(7), DT),
        (np.zeros(7), np.zeros(7), np.array([0, 0, 0, 0, 0, 0, np.nan]), DT),
        (np.zeros(6), np.zeros(7), np.zeros(7), DT),
        (np.zeros(7), np.zeros(8), np.zeros(7), DT),
        (np.zeros(7), np.zeros(7), np.zeros((7, 1)), DT),
        (np.zeros(7), np.zeros(7), np.zeros(7), 0.0),
        (np.zeros(7), np.zeros(7), np.zeros(7), -DT),
        (np.zeros(7), np.zeros(7), np.zeros(7), float("nan")),
    ],
)
def test_step_rejects_bad_input(args) -> None:
    fj = FlexibleJoints()
    fj.reset(np.zeros(7))
    before = fj.theta.copy()
    with pytest.raises(FlexibleJointError):
        fj.step(*args)
    np.testing.assert_array_equal(fj.theta, before)  # state untouched


def test_reset_and_constructor_reject_bad_input() -> None:
    fj = FlexibleJoints()
    with pytest.raises(FlexibleJointError, match="shape"):
        fj.reset(np.zeros(3))
    with pytest.raises(FlexibleJointError, match="finite"):
        fj.reset(np.zeros(7), tau_s=np.full(7, np.nan))
    with pytest.raises(FlexibleJointError):
        FlexibleJoints(stiffness=np.zeros(7))
    with pytest.raises(FlexibleJointError):
        FlexibleJoints(rotor_inertia=np.ones(6))
    with pytest.raises(FlexibleJointError):
        FlexibleJoints(eps=float("nan"))
    with pytest.raises(ValueError):  # FlexibleJointError is a ValueError
        FlexibleJoints(d_tau=-np.ones(7))


# ------------------------------------------------------- motor-side friction (issue 13)
def test_motor_friction_steady_state_is_rejected_by_the_torque_loop() -> None:
    """Link moving at the constant velocity v* = f^-1((E + K_tau) tau_d): the motor side
    with friction settles at tau_s = tau_d - f(v*) / (E + K_tau) = 0, i.e. in steady
    motion the torque loop (2.18) makes the motor carry E + K_tau times tau_d and the
    friction takes all of it; without friction tau_s -> tau_d."""
    from models.realism.robot import RobotRealism
    from services.sim.friction import steady_velocity

    friction = RobotRealism().true_friction()
    tau_d = np.array([2.0, 1.5, 1.0, 0.8, 0.6, 0.3, 0.2])
    v_star = steady_velocity(friction, (1.0 + np.asarray(ARM_CONTROL.k_tau)) * tau_d)
    for fj, expected in ((FlexibleJoints(friction=friction), np.zeros(7)),
                         (FlexibleJoints(), tau_d)):
        fj.reset(Q0, qd=v_star)
        q = Q0.copy()
        for _ in range(3000):
            tau_s = fj.step(q, v_star, tau_d, DT)
            q = q + DT * v_star
        np.testing.assert_allclose(tau_s, expected, atol=1e-6)
        np.testing.assert_allclose(fj.theta_dot, v_star, atol=1e-9)
    np.testing.assert_allclose(FlexibleJoints(friction=friction).tau_friction, 0.0)
