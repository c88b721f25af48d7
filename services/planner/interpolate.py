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

from models.bspline import CubicBSpline, PiecewiseTrajectory, fit_through_nodes
from schemas.planning import BSplineSegment

__all__ = [
    "interpolate_nodes",
    "segment_message",
    "segment_spline",
    "spline_of",
    "trajectory_of",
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


def _fit(q: np.ndarray, qd: np.ndarray, u: np.ndarray, duration: float) -> CubicBSpline:
    Q, t, du0, duN = interpolate_nodes(q, qd, u)
    d0 = duration * np.concatenate([qd[:, 0], u[:, 0]]), du0
    dN = duration * np.concatenate([qd[:, -1], u[:, -1]]), duN
    return fit_through_nodes(t, Q, np.concatenate(d0), np.concatenate(dN))


def segment_spline(q: np.ndarray, qd: np.ndarray, u: np.ndarray, duration: float) -> CubicBSpline:
    """The 21-channel spline of one solution over t' in [0, 1] (4.47)-(4.61)."""
    return _fit(q, qd, u, duration)


def segment_message(name: str, t_start: float, duration: float,
                    spline: CubicBSpline) -> BSplineSegment:
    """The wire form of a segment: knots, control points, duration (4.63)."""
    return BSplineSegment(
        name=name, t_start=float(t_start), duration=float(duration), degree=spline.degree,
        dim=spline.dim, knots=spline.knots.tolist(),
        control_points=[list(map(float, row)) for row in spline.control_points],
    )


def spline_of(segment: BSplineSegment) -> CubicBSpline:
    """Rebuild the spline of a wire segment."""
    return CubicBSpline.from_knots_and_control_points(segment.knots, segment.control_points,
                                                      segment.degree)


def trajectory_of(segments: list[BSplineSegment]) -> PiecewiseTrajectory:
    """(4.63a) / (4.63b): the whole-timeline trajectory of consecutive segments."""
    return PiecewiseTrajectory([(s.t_start, s.duration, spline_of(s)) for s in segments])
