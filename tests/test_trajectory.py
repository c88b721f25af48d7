"""Tests of models/trajectory.py: segments in absolute time (4.55), (4.62) and the
timeline (4.63a/b), evaluated vectorised (de Boor) and at one time (exact pieces)."""

from __future__ import annotations

import numpy as np
import pytest

from models.bspline import fit_through_nodes
from models.trajectory import Segment, Timeline, TrajectoryError


# ---------------------------------------------------------------- time scaling (4.55)
def test_time_scaling_derivatives_scale_with_one_over_T():
    """Fit in t' = t / T with T dQ/dt (4.55): d^k/dt^k = T^-k d^k/dt'^k, and the result
    equals a spline fitted directly in absolute time."""
    T, t0 = 2.5, 1.0
    t_abs = t0 + T * np.array([0.0, 0.1, 0.35, 0.6, 0.8, 1.0])
    rng = np.random.default_rng(500)
    Q = rng.normal(size=(6, 2))
    Qd0, QdN = rng.normal(size=2), rng.normal(size=2)  # per second
    spl_norm = fit_through_nodes((t_abs - t0) / T, Q, T * Qd0, T * QdN)
    spl_abs = fit_through_nodes(t_abs, Q, Qd0, QdN)
    seg = Segment("approach", t0, T, spl_norm)
    t = np.linspace(t0, t0 + T, 41)
    for order in range(4):
        np.testing.assert_allclose(
            seg.derivative(t, order),
            spl_norm.evaluate((t - t0) / T, order) / T**order,
            rtol=1e-12,
            atol=1e-12,
        )
        np.testing.assert_allclose(
            seg.derivative(t, order), spl_abs.evaluate(t, order), rtol=1e-8, atol=1e-8
        )
    np.testing.assert_allclose(seg.derivative(t_abs[0], 1), Qd0, atol=1e-9)
    np.testing.assert_allclose(seg.derivative(t_abs[-1], 1), QdN, atol=1e-9)
    # the exact cubic pieces of one-time evaluation are the same curve
    for x in t:
        for order, value in enumerate(seg.evaluate(x)):
            np.testing.assert_allclose(value, seg.derivative(x, order), rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------- timeline (4.63)
def _three_segments():
    """Robot timeline [0, T1], [T1, T1 + T2], [T1 + T2, T] joined with C1 node data."""
    T1, T2, T3 = 4.0, 0.5, 3.0
    rng = np.random.default_rng(600)
    dim = 2
    joints = rng.normal(size=(4, dim))  # values at 0, T1, T1 + T2, T
    rates = np.vstack((np.zeros(dim), rng.normal(size=(2, dim)), np.zeros(dim)))  # per s
    segs = []
    t_start = 0.0
    for i, (name, T) in enumerate(zip(("approach", "grasp", "retreat"), (T1, T2, T3),
                                      strict=True)):
        s = np.linspace(0.0, 1.0, 6)
        mid = rng.normal(size=(4, dim))
        Q = np.vstack((joints[i], mid, joints[i + 1]))
        segs.append(Segment(name, t_start, T,
                            fit_through_nodes(s, Q, T * rates[i], T * rates[i + 1])))
        t_start += T
    return Timeline(segs), (T1, T2, T3), joints, rates


def test_piecewise_robot_timeline_463a():
    traj, (T1, T2, T3), joints, rates = _three_segments()
    T = T1 + T2 + T3
    assert traj.t_start == 0.0 and traj.t_end == pytest.approx(T)
    # Segment boundaries: values and first derivatives continuous, node values hit.
    for k, tb in enumerate((0.0, T1, T1 + T2, T)):
        for order, ref in ((0, joints[k]), (1, rates[k])):
            np.testing.assert_allclose(traj.evaluate(tb)[order], ref, atol=1e-9)
            if 0.0 < tb < T:
                np.testing.assert_allclose(traj.evaluate(tb - 1e-9)[order], ref, atol=1e-6)
    # Inside segment 2 the value comes from spline 2 at t' = (t - T1) / T2.
    seg2 = traj.segments[1]
    spl2 = seg2.spline
    t = T1 + 0.3 * T2
    np.testing.assert_allclose(seg2.derivative(t), spl2.evaluate(0.3), atol=1e-14)
    np.testing.assert_allclose(seg2.derivative(t, 2), spl2.evaluate(0.3, 2) / T2**2,
                               atol=1e-12)
    pos, _, acc = traj.evaluate(t)
    np.testing.assert_allclose(pos, spl2.evaluate(0.3), atol=1e-12)
    np.testing.assert_allclose(acc, spl2.evaluate(0.3, 2) / T2**2, atol=1e-9)
    # Hold before 0 and after T: constant value, zero derivatives.
    for t_out, value in ((-1.0, joints[0]), (T + 5.0, joints[3])):
        pos, vel, acc = traj.evaluate(t_out)
        np.testing.assert_allclose(pos, value, atol=1e-10)
        assert np.all(vel == 0.0) and np.all(acc == 0.0)
    # Vectorised over t (de Boor), same as one by one, and as the one-time pieces.
    for seg in traj.segments:
        ts = np.linspace(seg.t_start, seg.t_end, 33)
        vel = seg.sample(ts)[1]
        assert vel.shape == (2, 33)
        np.testing.assert_array_equal(vel, np.array([seg.derivative(x, 1) for x in ts]).T)
        np.testing.assert_allclose(vel, np.array([seg.evaluate(x)[1] for x in ts]).T,
                                   atol=1e-9)


def test_piecewise_hand_window_463b():
    """Hand: one spline over [T1, T1 + T2], the start value before, the end value after."""
    T1, T2 = 4.0, 0.5
    s = np.linspace(0.0, 1.0, 8)
    Q = np.column_stack((np.linspace(0.1, 0.9, 8) ** 2, np.sin(np.linspace(0.0, 3.0, 8))))
    hand = Timeline([Segment("fingers", T1, T2,
                             fit_through_nodes(s, Q, [0.0, 0.0], [0.0, 0.0]))])
    for t in (0.0, 2.0, T1 - 1e-12):
        pos, vel, _ = hand.evaluate(t)
        np.testing.assert_allclose(pos, Q[0], atol=1e-10)
        np.testing.assert_array_equal(vel, np.zeros(2))
    np.testing.assert_allclose(hand.evaluate(T1 + T2)[0], Q[-1], atol=1e-10)
    for t in (T1 + T2 + 1e-9, 9.0):
        np.testing.assert_allclose(hand.evaluate(t)[0], Q[-1], atol=1e-10)
    np.testing.assert_array_equal(hand.evaluate(9.0)[2], np.zeros(2))
    np.testing.assert_allclose(hand.evaluate(T1 + s[3] * T2)[0], Q[3], atol=1e-10)


def test_piecewise_gap_holds_previous_end_and_validation():
    s = np.linspace(0.0, 1.0, 4)
    a = fit_through_nodes(s, np.arange(4.0)[:, None], [0.0], [0.0])
    b = fit_through_nodes(s, 10.0 + np.arange(4.0)[:, None], [0.0], [0.0])
    traj = Timeline([Segment("approach", 0.0, 1.0, a), Segment("grasp", 2.0, 1.0, b)])
    np.testing.assert_allclose(traj.evaluate(1.5)[0], [3.0], atol=1e-10)
    np.testing.assert_array_equal(traj.evaluate(1.5)[1], [0.0])
    np.testing.assert_allclose(traj.evaluate(2.0)[0], [10.0], atol=1e-10)
    with pytest.raises(TrajectoryError, match="overlap"):
        Timeline([Segment("approach", 0.0, 1.0, a), Segment("grasp", 0.5, 1.0, b)])
    with pytest.raises(ValueError):
        Timeline([Segment("approach", 0.0, 0.0, a)])
    with pytest.raises(ValueError):
        Timeline([])


# ---------------------------------------------------------------- wire form
def test_message_round_trip_and_refusals():
    """to_message / from_message keep the segment; a non-cubic or non-finite segment is
    refused when it arrives (not in a 1 kHz tick)."""
    rng = np.random.default_rng(7)
    s = np.linspace(0.0, 1.0, 11)
    seg = Segment("approach", 1.5, 2.0, fit_through_nodes(s, rng.normal(size=(11, 21)),
                                                         np.zeros(21), np.zeros(21)))
    back = Segment.from_message(seg.to_message())
    assert (back.name, back.t_start, back.duration) == ("approach", 1.5, 2.0)
    assert np.array_equal(back.spline.knots, seg.spline.knots)
    assert np.array_equal(back.spline.control_points, seg.spline.control_points)
    ts = np.linspace(1.5, 3.5, 9)
    for k, x in enumerate(seg.sample(ts)):  # 21 channels: the [q, qd, u] groups (4.47)
        assert x.shape == (7, 9)
        np.testing.assert_allclose(x, np.array([back.evaluate(t)[k] for t in ts]).T,
                                   atol=1e-9)
    msg = seg.to_message()
    with pytest.raises(TrajectoryError, match="cubic"):
        Segment.from_message(msg.model_copy(update={"degree": 2}))
