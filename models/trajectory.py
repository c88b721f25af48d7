"""The reference on the whole timeline (4.62)-(4.63): named spline segments in absolute
time, and the timeline that holds before, between and after them.

A ``Segment`` is one solution's spline (``models.bspline``, fitted in normalised time
t' = (t - t_start) / T, (4.55)) placed at its start time t_start [s] with its duration
T [s]: the approach T1, the grasp T2, the retreat T3 or the fingers (over the grasp
window). Absolute time maps linearly onto the spline's parameter domain and the
derivatives scale by (domain length / T)^k, i.e. 1/T^k for a spline over [0, 1]
(4.62)-(4.63). A segment of 3 x 7 channels holds the thesis' nodes Q_k = [q_k, qd_k,
u_k] (4.47): position, velocity and acceleration are its three channel groups; a
segment of other width holds positions only, and velocity and acceleration are its
time derivatives.

Two evaluations of the same curve:

- ``Segment.sample``: vectorised over times by de Boor's algorithm (the planner's
  online update, its verification, plots);
- ``Segment.evaluate``: one time, on the segment's exact cubic polynomial pieces in
  absolute time (one bisection and a Horner step: the controller's 1 kHz tick). The
  pieces are computed once per segment, eagerly by ``Segment.from_message`` (the
  controller's path) and otherwise at the first ``evaluate``.

A ``Timeline`` is consecutive segments (4.63a) for the robot, or the finger segment
(4.63b): segment i covers [t_start, t_end] (at a junction the earlier segment); before
the first it holds the first start value, in a gap the previous end value and after
the last the last end value, each with zero velocity and acceleration.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.bspline import CubicBSpline, interpolate_on_knots
from models.errors import ModelError
from schemas.planning import BSplineSegment

__all__ = ["N_JOINTS", "Segment", "Timeline", "TrajectoryError"]

FloatArray = NDArray[np.float64]
State = tuple[FloatArray, FloatArray, FloatArray]  # position, velocity, acceleration

N_JOINTS = 7  # joints of the arm, and of the hand
_ORDER_TOL = 1e-9  # relative slack of the time order of a timeline's segments


class TrajectoryError(ModelError):
    """A segment or timeline that cannot be used (not cubic, not finite, overlapping)."""


@dataclass(frozen=True)
class _Pieces:
    """Exact cubic pieces in absolute time: c0 + c1 dt + c2 dt^2 + c3 dt^3, dt = t -
    breaks[i]; ``coeffs`` (n, 4, dim)."""

    breaks: list[float]
    coeffs: FloatArray
    state_channels: bool  # 3 x 7 channels [q, qd, u]


@dataclass(frozen=True)
class Segment:
    """One named segment of the reference: ``spline`` over [t_start, t_start + duration]
    [s] (module docstring)."""

    name: str
    t_start: float
    duration: float
    spline: CubicBSpline

    @property
    def t_end(self) -> float:
        """End [s] of the segment."""
        return self.t_start + self.duration

    def offset(self, delta: ArrayLike) -> Segment:
        """The segment moved by the constant ``delta`` in every channel: B-spline basis
        functions sum to one (4.48), so adding delta to each control point adds delta to
        the curve and leaves every derivative as it was."""
        s = self.spline
        moved = CubicBSpline(s.knots, s.control_points + np.asarray(delta, dtype=float),
                             s.degree)
        return Segment(self.name, self.t_start, self.duration, moved)

    def faded_offset(self, delta: ArrayLike, fraction: float = 1.0) -> Segment:
        """The joint positions moved by ``delta`` [rad] at the start, fading to no move
        over the first ``fraction`` of the segment: delta w(tau), tau = (t - t_start) /
        (fraction T) clipped to [0, 1], w = 1 - (10 tau^3 - 15 tau^4 + 6 tau^5), whose
        first and second derivatives vanish at both ends of the fade (the start's
        velocity and acceleration and the rest after the fade are kept). A 3 x 7-channel
        segment gets delta w' / (fraction T) and delta w'' / (fraction T)^2 on its
        velocity and acceleration channels. The move is interpolated on the segment's
        knots (``interpolate_on_knots``): exact at the ends; between them, for a fade
        over the whole of a 20-interval segment, within 1e-5 |delta| in every channel,
        over half (a quarter) of a 4-s one within 2e-4 (2.5e-3) |delta| in q, 0.008
        (0.06) |delta| / s in qd and 0.15 (1.4) |delta| / s^2 in u: the fade's end is a
        kink of w'' that the cubic pieces round off."""
        d = np.asarray(delta, dtype=float)
        if not 0.0 < fraction <= 1.0:
            raise TrajectoryError(f"segment {self.name!r}: fade fraction {fraction} "
                                  "outside (0, 1]")
        s = self.spline
        a, b = s.domain
        T = fraction * self.duration  # [s] of the fade
        state = s.dim == 3 * N_JOINTS

        def move(u: FloatArray) -> FloatArray:
            tau = np.clip((u - a) / ((b - a) * fraction), 0.0, 1.0)
            w = 1.0 - tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
            cols = [np.outer(w, d)]
            if state:
                w1 = -30.0 * tau ** 2 * (1.0 - tau) ** 2
                w2 = -60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
                cols += [np.outer(w1 / T, d), np.outer(w2 / T ** 2, d)]
            return np.hstack(cols)

        if d.shape != ((N_JOINTS,) if state else (s.dim,)):
            raise TrajectoryError(f"segment {self.name!r}: delta of shape {d.shape}")
        fade = interpolate_on_knots(s.knots, move, s.degree)
        moved = CubicBSpline(s.knots, s.control_points + fade.control_points.reshape(
            s.control_points.shape), s.degree)
        return Segment(self.name, self.t_start, self.duration, moved)

    # ------------------------------------------------------------------ wire form
    @classmethod
    def from_message(cls, msg: BSplineSegment) -> Segment:
        """The segment of a wire message, its exact pieces computed (cubic only)."""
        if msg.degree != 3:
            raise TrajectoryError(f"segment {msg.name!r}: only cubic splines, got {msg.degree}")
        spline = CubicBSpline.from_knots_and_control_points(
            np.asarray(msg.knots, dtype=float), np.asarray(msg.control_points, dtype=float), 3)
        seg = cls(msg.name, msg.t_start, msg.duration, spline)
        seg._pieces  # noqa: B018 (computed and checked now, not in a 1 kHz tick)
        return seg

    def to_message(self) -> BSplineSegment:
        """The wire form: knots, control points, duration (4.63)."""
        s = self.spline
        return BSplineSegment(
            name=self.name, t_start=float(self.t_start), duration=float(self.duration),
            degree=s.degree, dim=s.dim, knots=s.knots.tolist(),
            control_points=[list(map(float, row)) for row in s.control_points])

    # ------------------------------------------------------------------ vectorised
    def derivative(self, t: ArrayLike, order: int = 0) -> FloatArray:
        """d^k/dt^k of all channels at absolute time(s) t [s], clamped to the segment
        (4.55), (4.62): scalar t -> (dim,), t (M,) -> (M, dim)."""
        a, b = self.spline.domain
        s = a + np.clip((np.asarray(t, dtype=float) - self.t_start) / self.duration,
                        0.0, 1.0) * (b - a)
        if order == 0:
            return self.spline.evaluate(s)
        return self.spline.evaluate(s, order) * ((b - a) / self.duration) ** order

    def sample(self, t: ArrayLike) -> State:
        """(position, velocity, acceleration), each (channels, len(t)), at absolute
        times t [s] (4.63a), clamped to the segment."""
        if self.spline.dim == 3 * N_JOINTS:
            vals = self.derivative(t)
            n = N_JOINTS
            return vals[:, 0:n].T, vals[:, n:2 * n].T, vals[:, 2 * n:3 * n].T
        pos, vel, acc = (self.derivative(t, k).reshape(np.size(t), -1).T for k in range(3))
        return pos, vel, acc

    # ------------------------------------------------------------------ one time, 1 kHz
    @cached_property
    def _pieces(self) -> _Pieces:
        """Each knot span of the cubic spline as one cubic polynomial in absolute time."""
        spline = self.spline
        if spline.degree != 3:
            raise TrajectoryError(f"segment {self.name!r}: only cubic splines, "
                                  f"got {spline.degree}")
        a, b = spline.domain
        knots = np.unique(spline.knots)
        knots = knots[(knots >= a) & (knots <= b)]
        scale = self.duration / (b - a)  # dt/ds
        breaks = self.t_start + (knots - a) * scale
        # four samples of each span determine its cubic exactly: all spans in one
        # evaluation and one stacked solve of their Vandermonde systems
        s = np.linspace(knots[:-1], knots[1:], 4, axis=1)  # (spans, 4)
        values = spline.evaluate(s.ravel()).reshape(s.shape[0], 4, -1)
        dt = (s - knots[:-1, None]) * scale  # [s] from the span's start
        V = np.ones(dt.shape + (4,))
        V[..., 1:] = dt[..., None]
        np.multiply.accumulate(V[..., 1:], axis=-1, out=V[..., 1:])  # 1, dt, dt^2, dt^3
        c = np.linalg.solve(V, values)
        if not np.all(np.isfinite(c)):
            raise TrajectoryError(f"segment {self.name!r} is not finite")
        return _Pieces([float(x) for x in breaks], c, c.shape[2] == 3 * N_JOINTS)

    def evaluate(self, t: float) -> State:
        """(position, velocity, acceleration) at one absolute time t [s], clamped to the
        segment, from the exact cubic pieces."""
        p = self._pieces
        breaks = p.breaks
        t = min(max(t, breaks[0]), breaks[-1])
        i = min(max(bisect.bisect_right(breaks, t) - 1, 0), len(p.coeffs) - 1)
        c = p.coeffs[i]
        dt = t - breaks[i]
        pos = c[0] + dt * (c[1] + dt * (c[2] + dt * c[3]))
        if p.state_channels:
            n = N_JOINTS
            return pos[:n], pos[n:2 * n], pos[2 * n:]
        vel = c[1] + dt * (2.0 * c[2] + dt * 3.0 * c[3])
        acc = 2.0 * c[2] + 6.0 * dt * c[3]
        return pos, vel, acc


class Timeline:
    """Consecutive segments on the whole timeline (4.63) (module docstring).

    ``segments`` must be in time order, must not overlap, have durations > 0 and the
    same channels; raises ``TrajectoryError`` otherwise.
    """

    def __init__(self, segments: Sequence[Segment]) -> None:
        segs = tuple(segments)
        if not segs:
            raise TrajectoryError("need at least one segment")
        for seg in segs:
            if not seg.duration > 0.0:
                raise TrajectoryError(f"segment durations must be > 0, got {seg.duration}")
        tol = _ORDER_TOL * max(1.0, abs(segs[-1].t_end))
        for prev, nxt in zip(segs[:-1], segs[1:], strict=True):
            if nxt.t_start < prev.t_end - tol:
                raise TrajectoryError("segments must be in time order and must not overlap")
        if len({seg.spline.control_points.shape[1:] for seg in segs}) != 1:
            raise TrajectoryError("all segment splines must have the same channels")
        self.segments = segs

    @property
    def t_start(self) -> float:
        """Start [s] of the first segment."""
        return self.segments[0].t_start

    @property
    def t_end(self) -> float:
        """End [s] of the last segment."""
        return self.segments[-1].t_end

    def evaluate(self, t: float) -> State:
        """(position, velocity, acceleration) at one time t [s] (4.63)."""
        segs = self.segments
        if t < segs[0].t_start:
            return _held(segs[0], segs[0].t_start)
        for i, seg in enumerate(segs):
            if t < seg.t_start:  # in the gap before segment i
                return _held(segs[i - 1], segs[i - 1].t_end)
            if t <= seg.t_end:
                return seg.evaluate(t)
        return _held(segs[-1], segs[-1].t_end)

    def replaced(self, new: dict[str, Segment], names: Sequence[str]) -> Timeline:
        """This timeline with its segments named in both ``names`` and ``new`` replaced
        by the new ones, in time order."""
        segs = [new.get(s.name, s) if s.name in names else s for s in self.segments]
        return Timeline(sorted(segs, key=lambda s: s.t_start))


def _held(seg: Segment, t: float) -> State:
    """The position of ``seg`` at t [s] with zero velocity and acceleration (4.63)."""
    pos, _, _ = seg.evaluate(t)
    return pos, np.zeros_like(pos), np.zeros_like(pos)
