"""Tests of models/bspline.py: cubic interpolation with end derivatives (4.47)-(4.61).

The time scaling (4.55) and the timeline (4.62)-(4.63): tests/test_trajectory.py."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline, make_interp_spline

from models.bspline import CubicBSpline, averaged_knots, fit_through_nodes


def random_problem(n_intervals: int, dim: int = 3, seed: int = 0, uniform: bool = False):
    """Nodes at (non-)uniform times in [0, 1], random values and end derivatives."""
    rng = np.random.default_rng(seed)
    if uniform:
        s = np.linspace(0.0, 1.0, n_intervals + 1)
    else:
        gaps = rng.uniform(0.3, 1.0, size=n_intervals)
        s = np.concatenate(([0.0], np.cumsum(gaps) / gaps.sum()))
    Q = rng.normal(size=(n_intervals + 1, dim))
    return s, Q, rng.normal(size=dim), rng.normal(size=dim)


def cox_de_boor(i: int, p: int, knots: np.ndarray, s: float) -> float:
    """Textbook recursion (4.53a)-(4.53b), right end of the domain included."""
    if p == 0:
        if knots[i] <= s < knots[i + 1]:
            return 1.0
        last = np.flatnonzero(knots < knots[-1])[-1]  # last non-empty span
        return 1.0 if (s == knots[-1] and i == last) else 0.0
    out = 0.0
    if knots[i + p] > knots[i]:
        out += (s - knots[i]) / (knots[i + p] - knots[i]) * cox_de_boor(i, p - 1, knots, s)
    if knots[i + p + 1] > knots[i + 1]:
        out += (
            (knots[i + p + 1] - s)
            / (knots[i + p + 1] - knots[i + 1])
            * cox_de_boor(i + 1, p - 1, knots, s)
        )
    return out


N_CASES = [1, 2, 3, 4, 7, 20]


# ---------------------------------------------------------------- knots (4.50)-(4.52)
def test_averaged_knots_uniform_thesis_case():
    """t_bar_i = i / N (4.50) with N = 5: averaging (4.52c) gives the interior nodes."""
    knots = averaged_knots(np.linspace(0.0, 1.0, 6))
    np.testing.assert_allclose(knots, [0, 0, 0, 0, 0.2, 0.4, 0.6, 0.8, 1, 1, 1, 1], atol=1e-15)


def test_averaged_knots_nonuniform():
    s = np.array([0.0, 0.1, 0.5, 0.6, 1.0])  # N = 4 -> N - 1 = 3 interior knots
    knots = averaged_knots(s)
    expected_interior = [(0.0 + 0.1 + 0.5) / 3, (0.1 + 0.5 + 0.6) / 3, (0.5 + 0.6 + 1.0) / 3]
    np.testing.assert_allclose(knots, [0, 0, 0, 0, *expected_interior, 1, 1, 1, 1], atol=1e-15)


# ---------------------------------------------------------------- interpolation conditions
@pytest.mark.parametrize("n", N_CASES)
@pytest.mark.parametrize("uniform", [True, False], ids=["uniform", "nonuniform"])
def test_passes_through_nodes_with_end_derivatives(n, uniform):
    s, Q, D0, DN = random_problem(n, seed=n, uniform=uniform)
    spl = fit_through_nodes(s, Q, D0, DN)
    assert spl.degree == 3
    assert spl.control_points.shape == (n + 3, 3)  # N + 3 control points (4.47)
    assert spl.knots.shape == (n + 7,)  # N + p + 4 knots (4.51)
    np.testing.assert_allclose(spl.knots, averaged_knots(s))
    np.testing.assert_allclose(spl.evaluate(s), Q, atol=1e-10, rtol=0)
    np.testing.assert_allclose(spl.evaluate(s[0], 1), D0, atol=1e-9, rtol=0)
    np.testing.assert_allclose(spl.evaluate(s[-1], 1), DN, atol=1e-9, rtol=0)
    # End derivatives are the control-polygon end slopes (4.54).
    k = spl.knots
    np.testing.assert_allclose(
        3.0 / (k[4] - k[3]) * (spl.control_points[1] - spl.control_points[0]), D0, atol=1e-9
    )


def test_general_time_interval_and_scalar_values():
    """Times need not start at 0 or end at 1; a 1-D value array gives a scalar curve."""
    t = np.array([2.0, 2.5, 3.1, 4.0, 4.2])
    y = np.array([0.0, 1.0, -1.0, 0.5, 0.3])
    spl = fit_through_nodes(t, y, 0.7, -2.0)
    assert spl.domain == (2.0, 4.2)
    assert spl.control_points.shape == (7,)
    np.testing.assert_allclose(spl.evaluate(t), y, atol=1e-10)
    assert np.ndim(spl.evaluate(3.3)) == 0
    assert spl.evaluate(2.0, 1) == pytest.approx(0.7, abs=1e-9)
    assert spl.evaluate(4.2, 1) == pytest.approx(-2.0, abs=1e-9)


@pytest.mark.parametrize("n", [3, 7, 20])
def test_c2_continuity_across_interior_knots(n):
    s, Q, D0, DN = random_problem(n, seed=100 + n)
    spl = fit_through_nodes(s, Q, D0, DN)
    interior = spl.knots[4:-4]
    assert len(interior) == n - 1
    h = 1e-9
    fine = np.linspace(0.0, 1.0, 2001)
    for order in (0, 1, 2):
        scale = np.abs(spl.evaluate(fine, order)).max()
        left = spl.evaluate(interior - h, order)
        right = spl.evaluate(interior + h, order)
        assert np.abs(left - right).max() <= 1e-6 * scale
    # The third derivative does jump: it is a genuine piecewise cubic, not one polynomial.
    jumps = np.abs(spl.evaluate(interior - h, 3) - spl.evaluate(interior + h, 3)).max()
    assert jumps > 1e-3
    assert np.all(spl.evaluate(fine, 4) == 0.0)


# ---------------------------------------------------------------- independent references
@pytest.mark.parametrize("n", N_CASES)
def test_control_points_match_scipy_make_interp_spline(n):
    """SciPy's collocation solve with the same knots and bc_type gives the same spline."""
    s, Q, D0, DN = random_problem(n, seed=200 + n)
    spl = fit_through_nodes(s, Q, D0, DN)
    ref = make_interp_spline(s, Q, k=3, t=spl.knots, bc_type=([(1, D0)], [(1, DN)]))
    np.testing.assert_allclose(spl.control_points, ref.c, atol=1e-9, rtol=0)


@pytest.mark.parametrize("n", [2, 5, 11])
def test_evaluation_matches_scipy_bspline_and_cox_de_boor(n):
    s, Q, D0, DN = random_problem(n, seed=300 + n)
    spl = fit_through_nodes(s, Q, D0, DN)
    ref = BSpline(spl.knots, spl.control_points, 3, extrapolate=False)
    pts = np.concatenate((np.linspace(0.0, 1.0, 57), spl.knots[4:-4], [0.0, 1.0]))
    for order in range(4):
        np.testing.assert_allclose(
            spl.evaluate(pts, order), ref(pts, nu=order), atol=1e-8, rtol=1e-10
        )
    for x in (0.0, 0.123, 0.5, 0.77, 1.0):
        basis = np.array([cox_de_boor(i, 3, spl.knots, x) for i in range(n + 3)])
        assert basis.sum() == pytest.approx(1.0, abs=1e-14)  # partition of unity
        np.testing.assert_allclose(spl.evaluate(x), basis @ spl.control_points, atol=1e-12)


# ---------------------------------------------------------------- rebuild, validation
def test_from_knots_and_control_points_round_trip():
    s, Q, D0, DN = random_problem(6, seed=400)
    spl = fit_through_nodes(s, Q, D0, DN)
    wire = {"knots": spl.knots.tolist(), "control_points": spl.control_points.tolist()}
    rebuilt = CubicBSpline.from_knots_and_control_points(wire["knots"], wire["control_points"])
    x = np.linspace(0.0, 1.0, 33)
    for order in range(3):
        np.testing.assert_array_equal(rebuilt.evaluate(x, order), spl.evaluate(x, order))


def test_invalid_splines_are_rejected():
    knots = np.array([0, 0, 0, 0, 0.5, 1, 1, 1, 1], dtype=float)
    ctrl = np.zeros((5, 2))
    CubicBSpline.from_knots_and_control_points(knots, ctrl)
    with pytest.raises(ValueError, match="len\\(knots\\)"):
        CubicBSpline.from_knots_and_control_points(knots[:-1], ctrl)
    with pytest.raises(ValueError, match="non-decreasing"):
        CubicBSpline.from_knots_and_control_points(knots[::-1], ctrl)
    with pytest.raises(ValueError):
        CubicBSpline.from_knots_and_control_points(knots, np.full((5, 2), np.nan))
    with pytest.raises(ValueError):
        fit_through_nodes([0.0, 0.5, 0.5, 1.0], np.zeros((4, 2)), [0, 0], [0, 0])
    with pytest.raises(ValueError):
        fit_through_nodes([0.0, 1.0], np.zeros((3, 2)), [0, 0], [0, 0])


def test_domain_checks_and_extrapolation():
    spl = fit_through_nodes([0.0, 0.4, 1.0], [[0.0], [1.0], [0.0]], [0.0], [0.0])
    with pytest.raises(ValueError, match="domain"):
        spl.evaluate(1.01)
    with pytest.raises(ValueError, match="domain"):
        spl.evaluate(-0.01)
    np.testing.assert_allclose(spl.evaluate(1.0 + 1e-12), spl.evaluate(1.0))
    ref = BSpline(spl.knots, spl.control_points, 3, extrapolate=True)
    np.testing.assert_allclose(
        spl.evaluate([-0.2, 1.3], extrapolate=True), ref([-0.2, 1.3]), atol=1e-12
    )
    with pytest.raises(ValueError):
        spl.evaluate(0.5, derivative=-1)
