"""The equality-constrained optimum of the QP (4.68), condensed per joint."""

from __future__ import annotations

import numpy as np

from services.planner.online.config import QPWeights

__all__ = ["EqualityKKT"]


def _trapezoid_operator(n: int) -> np.ndarray:
    """T0 (n x n) with (T0 x)_0 = 0, (T0 x)_{k+1} = (T0 x)_k + (x_k + x_{k+1}) / 2.

    The trapezoidal collocation (4.2) of the double integrator, summed from node 0:
    x_k = x_0 + dt (T0 xdot)_k.
    """
    T0 = np.zeros((n, n))
    for k in range(1, n):
        T0[k] = T0[k - 1]
        T0[k, k - 1] += 0.5
        T0[k, k] += 0.5
    return T0


class EqualityKKT:
    """Exact optimum of (4.68) with its inequalities dropped, condensed per joint.

    With the double integrator (4.1) the linearised collocation (4.66) is solved
    forward from the fixed start deviation dx_0 (4.68c) by the trapezoid operator
    T = dt* T0 (``_trapezoid_operator``):

        dqd = dqd_0 + T du + d(dt) T0 u*,    dq = dq_0 + T dqd + d(dt) T0 qd*.

    So every joint's (dq, dqd) is affine in its own du and in the common d(dt), and
    (4.68a) (diagonal Q) is a sum over joints of one quadratic with the same Hessian
    H = w_q B_q'B_q + w_qd B_v'B_v + w_u I. The end conditions dx_N = x_T - x*_N (4.68c)
    are two rows E per joint; du_0 = 0 (and du_N = 0) remove columns. One (m+2)
    KKT matrix serves all seven joints; for fixed d(dt) the optimum is affine in d(dt),
    so the reduced cost is a 1-D convex quadratic in d(dt), minimised in closed form
    and clipped to [0, d(dt)_max] (4.68e) (exact: a convex 1-D function's minimiser on
    an interval is the clipped unconstrained one).

    If the result also meets every inequality row of (4.68d,f) and the linearised
    (4.36), it is the optimum of the full QP (KKT conditions hold with zero
    inequality multipliers); ``SegmentQP`` checks that and otherwise hands it to
    OSQP as the warm start.
    """

    def __init__(self, n: int, fix_u_end: bool) -> None:
        self.n = n
        self.T0 = _trapezoid_operator(n)
        self.free = np.arange(1, n - 1 if fix_u_end else n)  # du_0 (and du_N) = 0
        self.T0f = self.T0[:, self.free]
        self.TT0f = self.T0 @ self.T0f
        self.Gq = self.TT0f.T @ self.TT0f  # B_q'B_q / dt^4
        self.Gv = self.T0f.T @ self.T0f  # B_v'B_v / dt^2
        self.k_steps = self.T0 @ np.ones(n)  # (T0 1)_k = k

    def solve(self, w: QPWeights, qd: np.ndarray, u: np.ndarray, dt: float,
              dx_start: np.ndarray, dx_end: np.ndarray, ddt_max: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(dq, dqd, du) (7, n) and d(dt) [s] of the equality-constrained (4.68)."""
        n, m = self.n, len(self.free)
        T0 = self.T0
        Bv, Bq = dt * self.T0f, dt * dt * self.TT0f  # d(dqd)/d(du_F), d(dq)/d(du_F)
        q0, v0 = dx_start[:7], dx_start[7:]
        # the parts not set by du: constant (a, b) and per unit d(dt) (g, c); (7, n)
        b = np.repeat(v0[:, None], n, axis=1)
        a = q0[:, None] + dt * v0[:, None] * self.k_steps[None, :]
        c = u @ T0.T
        g = dt * (c @ T0.T) + qd @ T0.T
        H = (w.q * dt**4) * self.Gq + (w.qd * dt**2) * self.Gv + w.u * np.eye(m)
        E = np.vstack([Bq[-1], Bv[-1]])
        K = np.zeros((m + 2, m + 2))
        K[:m, :m], K[:m, m:], K[m:, :m] = H, E.T, E
        rhs = np.zeros((m + 2, 14))
        rhs[:m, :7] = -(w.q * Bq.T @ a.T + w.qd * Bv.T @ b.T)
        rhs[:m, 7:] = -(w.q * Bq.T @ g.T + w.qd * Bv.T @ c.T)
        rhs[m, :7], rhs[m + 1, :7] = dx_end[:7] - a[:, -1], dx_end[7:] - b[:, -1]
        rhs[m, 7:], rhs[m + 1, 7:] = -g[:, -1], -c[:, -1]
        S = np.linalg.solve(K, rhs)
        du0, du1 = np.zeros((7, n)), np.zeros((7, n))
        du0[:, self.free], du1[:, self.free] = S[:m, :7].T, S[:m, 7:].T
        dqd0 = b + dt * (du0 @ T0.T)
        dqd1 = c + dt * (du1 @ T0.T)
        dq0 = q0[:, None] + dt * (dqd0 @ T0.T)
        dq1 = dt * (dqd1 @ T0.T) + qd @ T0.T
        num = w.q * np.vdot(dq0, dq1) + w.qd * np.vdot(dqd0, dqd1) + w.u * np.vdot(du0, du1)
        den = (w.q * np.vdot(dq1, dq1) + w.qd * np.vdot(dqd1, dqd1) + w.u * np.vdot(du1, du1)
               + w.dt)
        t = min(max(-num / den, 0.0), ddt_max)
        return dq0 + t * dq1, dqd0 + t * dqd1, du0 + t * du1, float(t)
