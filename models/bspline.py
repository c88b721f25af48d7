"""Cubic B-spline interpolation with prescribed end derivatives (4.47)-(4.63).

A spline C(s) = sum_i B_{i,p}(s) P_i (4.47) of degree p = 3 (C^2, (4.48)-(4.49)) passes
through all N + 1 nodes Q_k at parameters s_0 < ... < s_N (4.56) and has prescribed
first derivatives D_0, D_N at both ends (4.54), (4.57); hence N + 3 control points.
The knot vector is clamped (4.52a)-(4.52b) with N - 1 interior knots by averaging
(4.52c): ``t_{K, j+p+1} = (1/p) sum_{i=j}^{j+p-1} s_i, j = 0..N-2`` (Piegl & Tiller,
*The NURBS Book*, Sec. 9.2.2, eq. (9.22)), which satisfies the Schoenberg-Whitney
condition, so the collocation system (4.58)-(4.61) is non-singular. The system is
assembled in the row order of (4.59)-(4.60) and solved here with NumPy (our own
Cox-de Boor basis, not SciPy; ``tests/test_bspline.py`` checks the result against
``scipy.interpolate.make_interp_spline`` with the same knots).

Parameter and time: a spline is defined over its own parameter s in
[knots[p], knots[-p-1]], and derivatives are with respect to s. To follow the thesis,
fit in normalised time s = t' = t / T (4.55) with times ``t_k / T`` and end derivatives
``T * dQ/dt``; ``models.trajectory.Segment`` maps absolute time onto the spline's
parameter and scales the derivatives by (domain length / duration)^k, i.e. by 1/T^k
for a spline over [0, 1] (4.62)-(4.63). Fitting directly in absolute time (times in [s],
derivatives per second) is equally valid: averaging knots commute with affine time
maps, so both give the same curve.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.errors import ModelError

__all__ = ["CubicBSpline", "averaged_knots", "fit_through_nodes", "interpolate_on_knots"]

FloatArray = NDArray[np.float64]

_DOMAIN_TOL = 1e-9  # relative tolerance for parameters just outside the domain


def _basis_matrix(knots: FloatArray, degree: int, n_ctrl: int, s: FloatArray) -> FloatArray:
    """B_{i,p}(s) for all i (4.53a)-(4.53b), Cox-de Boor, as an (len(s), n_ctrl) matrix.

    The last span is closed on the right so that s = knots[-1] evaluates to the end.
    """
    s = np.asarray(s, dtype=float)
    m = len(knots) - 1
    # Degree 0 (4.53a), with the right end of the domain included in the last span.
    B = np.zeros((s.size, m))
    span = _find_span(knots, degree, n_ctrl, s)
    B[np.arange(s.size), span] = 1.0
    for p in range(1, degree + 1):
        B_new = np.zeros((s.size, m - p))
        for i in range(m - p):
            den_l = knots[i + p] - knots[i]
            den_r = knots[i + p + 1] - knots[i + 1]
            term = np.zeros(s.size)
            if den_l > 0.0:
                term += (s - knots[i]) / den_l * B[:, i]
            if den_r > 0.0:
                term += (knots[i + p + 1] - s) / den_r * B[:, i + 1]
            B_new[:, i] = term
        B = B_new
    return B[:, :n_ctrl]


def _find_span(knots: FloatArray, degree: int, n_ctrl: int, s: FloatArray) -> NDArray[np.intp]:
    """Index k with knots[k] <= s < knots[k+1], clipped to the valid spans [p, n-1]."""
    k = np.searchsorted(knots, s, side="right") - 1
    return np.clip(k, degree, n_ctrl - 1)


def _de_boor(knots: FloatArray, coeffs: FloatArray, degree: int, s: FloatArray) -> FloatArray:
    """Evaluate sum_i B_{i,p}(s) P_i (4.47) by de Boor's algorithm; coeffs (n, dim)."""
    n_ctrl = coeffs.shape[0]
    k = _find_span(knots, degree, n_ctrl, s)
    idx = k[:, None] - degree + np.arange(degree + 1)[None, :]
    d = coeffs[idx].copy()  # (M, p+1, dim)
    for r in range(1, degree + 1):
        for j in range(degree, r - 1, -1):
            i = k - degree + j
            den = knots[i + degree + 1 - r] - knots[i]
            alpha = ((s - knots[i]) / den)[:, None]
            d[:, j] = (1.0 - alpha) * d[:, j - 1] + alpha * d[:, j]
    return d[:, degree]


def _derivative_coeffs(knots: FloatArray, coeffs: FloatArray, degree: int) -> FloatArray:
    """Control points of the derivative spline (degree p - 1, knots[1:-1])."""
    den = knots[degree + 1 : degree + len(coeffs)] - knots[1 : len(coeffs)]
    diff = coeffs[1:] - coeffs[:-1]
    scale = np.divide(degree, den, out=np.zeros_like(den), where=den > 0.0)
    return diff * scale[:, None]


def averaged_knots(params: ArrayLike, degree: int = 3) -> FloatArray:
    """Clamped knot vector by averaging (4.52a)-(4.52c) for interpolation of N + 1 nodes
    at ``params`` with both end derivatives: N + p + 4 knots, N - p + 2 of them interior.

    For p = 3 that is N - 1 interior knots, each the mean of 3 consecutive parameters.
    """
    u = np.asarray(params, dtype=float)
    N = len(u) - 1
    interior = [np.mean(u[j : j + degree]) for j in range(N - degree + 2)]
    return np.concatenate((np.full(degree + 1, u[0]), interior, np.full(degree + 1, u[-1])))


@dataclass(frozen=True, eq=False)
class CubicBSpline:
    """B-spline curve C(s) = sum_i B_{i,p}(s) P_i (4.47); p = 3 unless rebuilt otherwise.

    ``knots`` (n + p + 1,) non-decreasing, ``control_points`` (n, dim) or (n,) for a
    scalar curve. Build with :func:`fit_through_nodes` or, e.g. from a wire message,
    with :meth:`from_knots_and_control_points`.
    """

    knots: FloatArray
    control_points: FloatArray
    degree: int = 3

    def __post_init__(self) -> None:
        knots = np.array(self.knots, dtype=float)
        ctrl = np.array(self.control_points, dtype=float)
        p = int(self.degree)
        if p < 0:
            raise ModelError(f"degree must be >= 0, got {p}")
        if knots.ndim != 1 or ctrl.ndim not in (1, 2):
            raise ModelError("knots must be 1-D and control_points 1-D or 2-D")
        n = ctrl.shape[0]
        if n < p + 1:
            raise ModelError(f"need at least degree + 1 = {p + 1} control points, got {n}")
        if len(knots) != n + p + 1:
            raise ModelError(
                f"need len(knots) = n_control_points + degree + 1 = {n + p + 1}, got {len(knots)}"
            )
        if not np.all(np.isfinite(knots)) or not np.all(np.isfinite(ctrl)):
            raise ModelError("knots and control points must be finite")
        if np.any(np.diff(knots) < 0.0):
            raise ModelError("knots must be non-decreasing (4.51)")
        if not knots[p] < knots[n]:
            raise ModelError("the spline domain [knots[p], knots[n]] is empty")
        knots.setflags(write=False)
        ctrl.setflags(write=False)
        object.__setattr__(self, "knots", knots)
        object.__setattr__(self, "control_points", ctrl)
        object.__setattr__(self, "degree", p)

    @classmethod
    def from_knots_and_control_points(
        cls, knots: ArrayLike, control_points: ArrayLike, degree: int = 3
    ) -> CubicBSpline:
        """Rebuild a spline from its knot vector and control points (validated)."""
        return cls(
            np.asarray(knots, dtype=float), np.asarray(control_points, dtype=float), int(degree)
        )

    @property
    def domain(self) -> tuple[float, float]:
        """Parameter interval [s_start, s_end] = [knots[p], knots[n]]."""
        n = self.control_points.shape[0]
        return float(self.knots[self.degree]), float(self.knots[n])

    @property
    def dim(self) -> int:
        """Dimension of the curve's values (1 for a scalar curve)."""
        return 1 if self.control_points.ndim == 1 else int(self.control_points.shape[1])

    def evaluate(self, s: ArrayLike, derivative: int = 0, extrapolate: bool = False) -> FloatArray:
        """d^k C / ds^k at ``s`` (scalar or (M,)); returns (dim,) or (M, dim) values.

        For a scalar curve the trailing dim axis is dropped. Parameters outside the
        domain raise ``ValueError`` unless ``extrapolate`` (end polynomial continued);
        parameters within a relative 1e-9 of an end are clamped onto it.
        """
        if derivative < 0:
            raise ModelError(f"derivative order must be >= 0, got {derivative}")
        s_arr = np.asarray(s, dtype=float)
        scalar = s_arr.ndim == 0
        s_flat = np.atleast_1d(s_arr).ravel()
        a, b = self.domain
        if not extrapolate:
            tol = _DOMAIN_TOL * max(b - a, abs(a), abs(b))
            if np.any(s_flat < a - tol) or np.any(s_flat > b + tol) or np.any(np.isnan(s_flat)):
                raise ModelError(f"parameter outside the spline domain [{a}, {b}]")
            s_flat = np.clip(s_flat, a, b)
        if derivative > self.degree:
            out = np.zeros((s_flat.size, self.dim))
        else:
            knots, ctrl, p = self._derivative_data(derivative)
            out = _de_boor(knots, ctrl, p, s_flat)
        if self.control_points.ndim == 1:
            out = out[:, 0]
        return out[0] if scalar else out.reshape(s_arr.shape + out.shape[1:])

    def __call__(self, s: ArrayLike, derivative: int = 0) -> FloatArray:
        """Shorthand for :meth:`evaluate`."""
        return self.evaluate(s, derivative)

    def _derivative_data(self, order: int) -> tuple[FloatArray, FloatArray, int]:
        """(knots, control points (n, dim), degree) of the order-th derivative, cached."""
        cache: dict[int, tuple[FloatArray, FloatArray, int]] = self.__dict__.setdefault(
            "_derivative_cache", {}
        )
        if order not in cache:
            if order == 0:
                ctrl = self.control_points.reshape(self.control_points.shape[0], -1)
                cache[0] = (self.knots, ctrl, self.degree)
            else:
                knots, ctrl, p = self._derivative_data(order - 1)
                cache[order] = (knots[1:-1], _derivative_coeffs(knots, ctrl, p), p - 1)
        return cache[order]


def fit_through_nodes(
    times: ArrayLike, values: ArrayLike, d_start: ArrayLike, d_end: ArrayLike
) -> CubicBSpline:
    """Cubic spline through all nodes with given end first derivatives (4.50)-(4.61).

    ``times`` (N + 1,) strictly increasing parameters s_k (the thesis uses t'_k = k / N,
    (4.50)); ``values`` (N + 1, dim) or (N + 1,) nodes Q_k; ``d_start``, ``d_end`` the
    derivatives dC/ds at s_0 and s_N (in the thesis' normalised time: T * dQ/dt).
    Returns the spline with N + 3 control points and averaged knots (4.52).
    """
    s = np.asarray(times, dtype=float)
    Q = np.asarray(values, dtype=float)
    scalar = Q.ndim == 1
    Q2 = Q.reshape(Q.shape[0], -1)
    if s.ndim != 1 or len(s) < 2:
        raise ModelError("need at least two node times")
    if Q2.shape[0] != len(s):
        raise ModelError(f"{len(s)} times but {Q2.shape[0]} values")
    if np.any(np.diff(s) <= 0.0) or not np.all(np.isfinite(s)):
        raise ModelError("node times must be finite and strictly increasing")
    dim = Q2.shape[1]
    D0 = np.broadcast_to(np.asarray(d_start, dtype=float).reshape(-1), (dim,))
    DN = np.broadcast_to(np.asarray(d_end, dtype=float).reshape(-1), (dim,))

    p = 3
    N = len(s) - 1
    n_ctrl = N + 3
    knots = averaged_knots(s, p)
    B = _basis_matrix(knots, p, n_ctrl, s)  # (N+1, N+3) rows of (4.56)

    # Rows in the order of (4.59)/(4.60): Q_0, derivative at start, Q_1..Q_{N-1},
    # derivative at end, Q_N.
    A = np.zeros((n_ctrl, n_ctrl))
    rhs = np.zeros((n_ctrl, dim))
    A[0], rhs[0] = B[0], Q2[0]
    A[1, 0], A[1, 1] = -1.0, 1.0
    rhs[1] = (knots[p + 1] - knots[p]) / p * D0  # (4.57a)
    A[2 : N + 1], rhs[2 : N + 1] = B[1:N], Q2[1:N]
    A[N + 1, N + 1], A[N + 1, N + 2] = -1.0, 1.0
    rhs[N + 1] = (knots[n_ctrl] - knots[n_ctrl - 1]) / p * DN  # (4.57b)
    A[N + 2], rhs[N + 2] = B[N], Q2[N]
    P = np.linalg.solve(A, rhs)  # (4.61)
    return CubicBSpline(knots, P[:, 0] if scalar else P, p)


def interpolate_on_knots(knots: ArrayLike, fn: Callable[[FloatArray], FloatArray],
                         degree: int = 3) -> CubicBSpline:
    """The spline of ``degree`` on ``knots`` that takes the values ``fn(s)`` ((M,) ->
    (M,) or (M, dim)) at its Greville abscissae s_i = (k_{i+1} + ... + k_{i+p}) / p.

    The collocation matrix is non-singular there (Schoenberg-Whitney), so the interpolant
    is unique; on clamped knots the first and last abscissae are the domain's ends, so
    the ends are met exactly, and a polynomial of degree <= p is reproduced exactly.
    """
    k = np.asarray(knots, dtype=float)
    n_ctrl = len(k) - degree - 1
    if n_ctrl < degree + 1:
        raise ModelError(f"need at least {degree + 1} control points, got {n_ctrl}")
    s = np.array([np.mean(k[i + 1:i + degree + 1]) for i in range(n_ctrl)])
    values = np.asarray(fn(s), dtype=float)  # (n,) for a scalar curve, else (n, dim)
    B = _basis_matrix(k, degree, n_ctrl, s)
    return CubicBSpline(k, np.linalg.solve(B, values), degree)
