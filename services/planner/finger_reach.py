"""How far a finger joint can move, rest to rest, on the grid of the finger problem (4.19).

(4.19) puts the finger motion on N_G + 1 nodes over T2 with the trapezoidal rule (4.19b),
rest at both ends (4.19d) and the bounds (4.19e), (4.19f). The largest stroke
|q_h,N_G - q_h,0| of one joint on that grid is a small linear programme in the nodal
accelerations u_0 .. u_N (``grid_reach``). Without a binding velocity bound it has the
closed form (``grid_reach_closed_form``)

    even N_G: a T2^2 / 4 (1 - 2 / N_G^2),    odd N_G: a T2^2 / 4 (1 - 1 / N_G^2),

below the continuous bang-bang stroke a T2^2 / 4: 24.5 deg at N_G = 10 against 25 deg
for the proximal bound of 400 deg/s^2 (Table A.8). (4.17) must end inside this reach,
otherwise (4.19) is infeasible whatever (4.19c) asks.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

__all__ = ["grid_reach", "grid_reach_closed_form", "linear_travel_bound"]


def _velocity_rows(n_intervals: int, dt: float) -> np.ndarray:
    """Row k maps u_0..u_N to v_k (v_0 = 0): v_k = dt/2 (u_0 + 2 u_1 .. 2 u_k-1 + u_k)."""
    rows = np.zeros((n_intervals + 1, n_intervals + 1))
    for k in range(1, n_intervals + 1):
        rows[k, 0] += 1.0
        rows[k, k] += 1.0
        rows[k, 1:k] += 2.0
    return 0.5 * dt * rows


def grid_reach(a_max: float, v_max: float, duration: float, n_intervals: int) -> float:
    """Largest rest-to-rest stroke [rad] in ``duration`` [s] on ``n_intervals`` trapezoid
    intervals (4.19b) with |u_k| <= a_max [rad/s^2] and |v_k| <= v_max [rad/s]."""
    if n_intervals < 1:
        raise ValueError("n_intervals must be >= 1")
    dt = duration / n_intervals
    V = _velocity_rows(n_intervals, dt)
    # stroke = dt/2 sum_k (v_k + v_k+1) = dt sum_{k=1}^{N-1} v_k (v_0 = v_N = 0)
    cost = -dt * V[1:n_intervals].sum(axis=0)
    inner = V[1:n_intervals]
    res = linprog(cost, A_ub=np.vstack([inner, -inner]) if n_intervals > 1 else None,
                  b_ub=np.full(2 * (n_intervals - 1), v_max) if n_intervals > 1 else None,
                  A_eq=V[-1:], b_eq=[0.0], bounds=[(-a_max, a_max)] * (n_intervals + 1))
    if not res.success:
        raise RuntimeError(f"reach LP failed: {res.message}")
    return float(-res.fun)


def grid_reach_closed_form(a_max: float, duration: float, n_intervals: int) -> float:
    """``grid_reach`` when the velocity bound does not bind [rad]."""
    n = n_intervals
    return a_max * duration**2 / 4.0 * (1.0 - (2.0 if n % 2 == 0 else 1.0) / n**2)


def linear_travel_bound(a_y: float, duration: float, n_intervals: int) -> float:
    """Largest travel [m] of a coordinate y whose nodes lie exactly on a straight line
    (4.19c) from rest to rest (4.19d), for y moving as a double integrator with
    |d^2y/dt^2| <= a_y [m/s^2] on the trapezoidal grid (4.19b).

    Equal node steps delta from rest force the nodal velocities 0, 2 delta/dt, 0, ...
    and accelerations u_k = (-1)^k (c - 4 k delta / dt^2), whose largest magnitude is at
    least 2 N delta / dt^2 = 2 N^2 dy / T^2; so dy <= a_y T^2 / (2 N^2). (An odd N also
    leaves v_N = 2 delta / dt != 0: no travel at all.) y_G of the hand is not a double
    integrator, but to first order in the joint motion it is, with a_y the sum of
    |dy_G/dq_hi| a_i over the moving joints.
    """
    if n_intervals % 2:
        return 0.0
    return a_y * duration**2 / (2.0 * n_intervals**2)
