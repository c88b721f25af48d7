"""Joint friction in the sim: where it acts and how it is stepped (issue 13, item 2).

The model (viscous + smoothed Coulomb, tau_f = F_c tanh(qd / v_s) + F_v qd) and its
values are the profile's (``models.realism.robot.JointFriction``,
``RobotRealism.true_friction``). It opposes the velocity of the side it acts on:

* flexible joints: the motor side (harmonic drive and bearings sit between motor and
  torque sensor), at the motor velocity thetad; ``services.sim.flexible`` steps it with
  the rotor inertia B of Table A.6, which keeps the explicit step tame
  (dt f'(0) / B <= 0.05 with the profile's values);
* rigid joints: at the link velocity qd, applied with the joint torque. There the
  explicit step is unstable: the steepest slope f'(0) = F_c / v_s + F_v (up to 163 N m
  s/rad) against the smallest link inertias (0.02 kg m^2 on joint 7) gives
  dt max eig(D^-1 f'(0)) up to 7.7 over random poses (> 2: the velocity flips sign and
  grows). ``implicit_friction`` therefore linearises f at the current velocity and
  solves the step implicitly (one linear solve with the sim's D(q)): the torque held
  over the step is the one that would act at the end of it.

Pure: numpy in, numpy out; the sim core provides D(q) and the free acceleration.
"""

from __future__ import annotations

import numpy as np

from models.realism.robot import JointFriction

__all__ = ["explicit_step_gain", "implicit_friction", "slope", "steady_velocity"]


def slope(model: JointFriction, velocity: np.ndarray) -> np.ndarray:
    """d tau_f / d qd at ``velocity`` [N m s/rad] (per joint, positive)."""
    v = np.asarray(velocity, dtype=float) / model.velocity_scale
    return (np.asarray(model.coulomb) / model.velocity_scale / np.cosh(v) ** 2
            + np.asarray(model.viscous))


def explicit_step_gain(model: JointFriction, inertia: np.ndarray, dt: float) -> float:
    """max Re eig(dt M^-1 f'(0)) of the explicit friction step at rest on inertia M
    (a matrix, or a vector of diagonal inertias): < 1 decays monotonically, > 2 diverges."""
    m = np.asarray(inertia, dtype=float)
    m = np.diag(m) if m.ndim == 1 else m
    return float(np.linalg.eigvals(dt * np.linalg.solve(m, np.diag(model.slope_at_rest())))
                 .real.max())


def implicit_friction(model: JointFriction, velocity: np.ndarray, inertia: np.ndarray,
                      free_acceleration: np.ndarray, dt: float) -> np.ndarray:
    """Friction torque [N m] to hold over a step of ``dt`` [s] on a rigid arm.

    With v the velocity now, a = D^-1 (tau - C qd - g) the acceleration without friction
    (``free_acceleration``) and S = f'(v), the friction at the end of the step,
    linearised, tau_f = f(v) + S (v+ - v) with v+ = v + dt (a - D^-1 tau_f), solves
    (E + dt S D^-1) tau_f = f(v) + dt S a. It equals f(v) in steady motion (v+ = v),
    and the step is the implicit Euler step of the linearised friction (stable for any
    slope).
    """
    v = np.asarray(velocity, dtype=float)
    s = np.diag(slope(model, v))
    m_inv = np.linalg.inv(np.asarray(inertia, dtype=float))
    lhs = np.eye(len(v)) + dt * s @ m_inv
    rhs = model.torque(v) + dt * s @ np.asarray(free_acceleration, dtype=float)
    return np.linalg.solve(lhs, rhs)


def steady_velocity(model: JointFriction, torque: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """The velocity [rad/s] at which friction takes exactly ``torque`` [N m] per joint,
    f(v) = torque (f is strictly increasing, so it is unique; bisection)."""
    t = np.asarray(torque, dtype=float)
    fv = np.maximum(np.asarray(model.viscous), 1e-12)
    hi = np.abs(t) / fv + 1.0  # f(hi) >= F_v hi > |t|
    lo = -hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        above = model.torque(mid) > t
        hi, lo = np.where(above, mid, hi), np.where(above, lo, mid)
        if np.all(hi - lo < tol):
            break
    return 0.5 * (lo + hi)
