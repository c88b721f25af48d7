"""Synthetic plans for controller tests: smooth joint-space moves as plan messages."""

from __future__ import annotations

import numpy as np

from models.bspline import fit_through_nodes
from models.trajectory import Segment
from schemas.planning import BSplineSegment, Plan, TrajectoryUpdate


def smooth_nodes(q_start: np.ndarray, q_end: np.ndarray, n: int) -> np.ndarray:
    """Nodes of a rest-to-rest quintic blend from q_start to q_end, (n+1, dim)."""
    s = np.linspace(0.0, 1.0, n + 1)
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    return q_start[None, :] + blend[:, None] * (q_end - q_start)[None, :]


def segment(name: str, t_start: float, duration: float, nodes: np.ndarray,
            d_start: np.ndarray | None = None, d_end: np.ndarray | None = None
            ) -> BSplineSegment:
    """A plan segment through ``nodes`` in normalised time, end derivatives per second."""
    n = len(nodes) - 1
    dim = nodes.shape[1]
    d0 = np.zeros(dim) if d_start is None else d_start * duration
    d1 = np.zeros(dim) if d_end is None else d_end * duration
    spline = fit_through_nodes(np.linspace(0.0, 1.0, n + 1), nodes, d0, d1)
    return BSplineSegment(name=name, t_start=t_start, duration=duration, degree=3, dim=dim,
                          knots=spline.knots.tolist(),
                          control_points=spline.control_points.tolist())


def joint_move_plan(q_start: np.ndarray, q_end: np.ndarray, t_start: float,
                    duration: float, revision: int = 1, n: int = 20) -> Plan:
    """One 'approach' segment from q_start to q_end at rest at both ends."""
    seg = segment("approach", t_start, duration, smooth_nodes(q_start, q_end, n))
    return Plan(revision=revision, request_id="test", segments=[seg])


def update_from(plan_seg: BSplineSegment, q_new_end: np.ndarray, valid_from: float,
                base_revision: int, revision: int, n: int = 40) -> TrajectoryUpdate:
    """An update from ``valid_from`` that starts with the old segment's position,
    velocity and acceleration there and blends (quintic Hermite) to a new rest end."""
    old = Segment.from_message(plan_seg)
    p0, v0, a0 = old.evaluate(valid_from)
    t_end = plan_seg.t_start + plan_seg.duration
    T = t_end - valid_from
    s = np.linspace(0.0, 1.0, n + 1)[:, None]
    # quintic Hermite basis for (p, v, a) at s = 0 and (p, 0, 0) at s = 1
    h0 = 1 - 10 * s**3 + 15 * s**4 - 6 * s**5
    h1 = s - 6 * s**3 + 8 * s**4 - 3 * s**5
    h2 = 0.5 * (s**2 - 3 * s**3 + 3 * s**4 - s**5)
    h5 = 10 * s**3 - 15 * s**4 + 6 * s**5
    nodes = h0 * p0 + h1 * v0 * T + h2 * a0 * T**2 + h5 * q_new_end
    seg = segment(plan_seg.name, valid_from, T, nodes, d_start=v0)
    return TrajectoryUpdate(base_revision=base_revision, revision=revision,
                            valid_from=valid_from, segments=[seg])
