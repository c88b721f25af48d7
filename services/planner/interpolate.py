"""B-spline interpolation of the four solutions (4.47)-(4.63) and the plan segments.

Each solution is interpolated in normalised time t' = t / T (4.55) through all nodes
Q_k = [q_k, qd_k, u_k] (4.56) with prescribed end derivatives dQ/dt' = T [qd, u, du]
(4.57) by ``models.bspline.fit_through_nodes``; du at the ends is the one-sided
difference of u (the trapezoidal collocation assumes u piecewise linear). A segment
therefore has dim = 21 (robot and hand alike): channels 0-6 position, 7-13 velocity,
14-20 acceleration, as in (4.62).
"""

from __future__ import annotations

import numpy as np

from models.bspline import CubicBSpline, averaged_knots, fit_through_nodes
from schemas.planning import BSplineSegment

__all__ = [
    "interpolate_nodes",
    "segment_spline",
    "spline_of",
]


def interpolate_nodes(
    q: np.ndarray, qd: np.ndarray, u: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nodes Q_k = [q_k, qd_k, u_k] (N+1, 21), t'_k (4.50), and T du/dt at both ends."""
    n = q.shape[1]
    N = n - 1
    t = np.linspace(0.0, 1.0, n)  # (4.50)
    Q = np.vstack([q, qd, u]).T  # (N+1, 21)
    # d/dt' = T d/dt; T d(u)/dt ~ N (u_1 - u_0) since dt = T / N
    du0 = (u[:, 1] - u[:, 0]) * N
    duN = (u[:, -1] - u[:, -2]) * N
    return Q, t, du0, duN


def _end_derivatives(q: np.ndarray, qd: np.ndarray, u: np.ndarray, duration: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """dQ/dt' at both ends: T [qd, u, du/dt] (4.57), du/dt one-sided."""
    _, _, du0, duN = interpolate_nodes(q, qd, u)
    d0 = np.concatenate([duration * qd[:, 0], duration * u[:, 0], du0])
    dN = np.concatenate([duration * qd[:, -1], duration * u[:, -1], duN])
    return d0, dN


def _fit(q: np.ndarray, qd: np.ndarray, u: np.ndarray, duration: float) -> CubicBSpline:
    Q, t, _, _ = interpolate_nodes(q, qd, u)
    d0, dN = _end_derivatives(q, qd, u, duration)
    return fit_through_nodes(t, Q, d0, dN)


class _UniformFit:
    """The linear map of ``fit_through_nodes`` for N + 1 equidistant t'_k (4.50).

    The control points solve A P = R (4.58)-(4.61), with A fixed by the knots (4.52),
    i.e. by N alone, and R = [Q_0; c_0 D_0; Q_1 .. Q_{N-1}; c_N D_N; Q_N] (c the
    (4.57) knot-span factors). Fitting the unit vectors once gives A^-1, so that a
    re-interpolation in the online loop (Sec. 4.5) is one matrix product instead of
    a Cox-de Boor basis and a dense solve.
    """

    def __init__(self, n_nodes: int) -> None:
        N = n_nodes - 1
        n_ctrl = N + 3
        self.t = np.linspace(0.0, 1.0, n_nodes)
        self.knots = averaged_knots(self.t, 3)
        self.c0 = (self.knots[4] - self.knots[3]) / 3.0
        self.cN = (self.knots[n_ctrl] - self.knots[n_ctrl - 1]) / 3.0
        self.node_rows = np.r_[0, np.arange(2, N + 1), N + 2]  # rows of Q_0 .. Q_N in R
        eye = np.eye(n_ctrl)
        spline = fit_through_nodes(self.t, eye[self.node_rows], eye[1] / self.c0,
                                   eye[N + 1] / self.cN)
        self.inverse = spline.control_points  # P = A^-1 R
        self.n_ctrl = n_ctrl

    def fit(self, Q: np.ndarray, d0: np.ndarray, dN: np.ndarray) -> CubicBSpline:
        R = np.empty((self.n_ctrl, Q.shape[1]))
        R[self.node_rows] = Q
        R[1], R[-2] = self.c0 * d0, self.cN * dN
        return CubicBSpline(self.knots, self.inverse @ R, 3)


_UNIFORM: dict[int, _UniformFit] = {}


def segment_spline(q: np.ndarray, qd: np.ndarray, u: np.ndarray, duration: float) -> CubicBSpline:
    """The 21-channel spline of one solution over t' in [0, 1] (4.47)-(4.61).

    Same result as ``fit_through_nodes`` (to rounding), with the collocation inverse
    of each node count cached (``_UniformFit``).
    """
    n = q.shape[1]
    fit = _UNIFORM.get(n)
    if fit is None:
        fit = _UNIFORM[n] = _UniformFit(n)
    d0, dN = _end_derivatives(q, qd, u, duration)
    return fit.fit(np.vstack([q, qd, u]).T, d0, dN)


def spline_of(segment: BSplineSegment) -> CubicBSpline:
    """Rebuild the spline of a wire segment."""
    return CubicBSpline.from_knots_and_control_points(segment.knots, segment.control_points,
                                                      segment.degree)
