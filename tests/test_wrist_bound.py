"""The wrist bound |q6| <= WRIST_FOLD_MAX_DEG (links 5 and 7 touch near 111.9 deg) in the
offline problems (4.30), (4.44), (4.46) and the online QPs (4.68), and the retreat's
faded wire offset: the seed-9 self-collision of the realism benchmark (docs/benchmarks.md)
came from a retreat planned to 111 deg and carried 2.9 deg further by a constant offset."""

from __future__ import annotations

import numpy as np
import pytest

from models.bspline import CubicBSpline, fit_through_nodes, interpolate_on_knots
from models.grasp_object import random_object_pose
from models.params import WRIST_FOLD_MAX_DEG
from models.trajectory import Segment
from services.planner.messages import outcome_to_plan
from services.planner.online import OnlineUpdater, SegmentQP

CAP = np.radians(WRIST_FOLD_MAX_DEG)  # [rad]
#: pose 9 from the default start: its unbounded retreat bends q6 to 109.3 deg
FOLDING_SEED = 9


def _peak_q6(segments: dict) -> float:
    """[rad] largest |q6| of the robot segments, sampled at 1 kHz."""
    peak = 0.0
    for name, seg in segments.items():
        if name == "fingers":
            continue
        t = np.arange(seg.t_start, seg.t_end, 1e-3)
        peak = max(peak, float(np.abs(seg.sample(t)[0][5]).max()))
    return peak


def test_the_offline_plan_keeps_the_wrist_bound(planned, planner_with) -> None:
    """The default plan of a pose whose retreat folds the wrist stays within the bound
    (at the nodes, and within 0.05 deg between them); the same pose without the bound
    goes beyond it (the positive control)."""
    out = planned(FOLDING_SEED)
    assert out.success
    q0 = out.nodes["approach"]["q"][:, 0]
    assert abs(q0[5]) < CAP  # the start is inside: nothing widens the bound
    for name in ("approach", "grasp", "retreat"):
        assert np.abs(out.nodes[name]["q"][5]).max() <= CAP + 1e-7, name
    segs = {s.name: s for s in outcome_to_plan(out, "t", 1, 0.0).segments}
    segs = {n: Segment.from_message(s) for n, s in segs.items()}
    assert _peak_q6(segs) <= CAP + np.radians(0.05)
    free = planner_with(wrist_fold_max_deg=None).plan(random_object_pose(FOLDING_SEED))
    assert free.success
    assert np.abs(free.nodes["retreat"]["q"][5]).max() > CAP + np.radians(0.5)


def test_the_bound_widens_to_a_start_beyond_it(offline_planner) -> None:
    """A move from a start folded beyond the bound is feasible (the bound is widened to
    the start's |q6|) and never folds further than the start."""
    q0 = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 110.0, 0.0])
    q_goal = np.radians([20.0, 35.0, 0.0, -70.0, 0.0, 90.0, 0.0])
    res, spline, T = offline_planner.plan_move(q0, q_goal)
    assert res.success and spline is not None
    X = offline_planner.retreat.nlp.block(res.w, "X")
    assert np.abs(X[5]).max() <= abs(q0[5]) + 1e-7


def test_the_qp_keeps_the_wrist_bound(planned) -> None:
    """A retreat update whose free optimum folds q6 beyond a cap at the interior nodes
    keeps it within the cap with the bound (OSQP, the inequality active), and where the
    nominal itself is beyond the cap the update does not fold further. (A fixed end
    beyond the cap widens it: the regrasp loop, tests/test_online_regrasp.py.)"""
    H = random_object_pose(FOLDING_SEED)
    up = OnlineUpdater()
    up.reset(outcome_to_plan(planned(FOLDING_SEED), "t", 1, 2.0), H)
    r = up.segments["retreat"]
    q, qd, u, dt = up._nodes(r, r.t_start, 20)
    inner = slice(1, -1)
    peak = float(np.abs(q[5]).max())
    ends = max(abs(q[5, 0]), abs(q[5, -1]))
    assert peak > ends + np.radians(2.0)  # the wrist folds most between the ends
    cap = peak - np.radians(1.0)  # [rad] below the nominal's peak, above its ends
    # the start's q6 speed changed by 0.5 rad/s in the sense that folds the wrist
    for sign in (1.0, -1.0):
        dx_start = np.zeros(14)
        dx_start[12] = 0.5 * sign  # [rad/s]
        free = SegmentQP(21).solve(up.model, up.data, q, qd, u, dt, dx_start, np.zeros(14))
        assert free.ok
        folded = np.abs(q[5, inner] + free.dq[5, inner])
        limit = np.maximum(cap, np.abs(q[5, inner]))
        if np.any(folded > limit + 1e-3):
            break
    assert np.any(folded > limit + 1e-3)  # the free optimum breaks it: the bound must bite
    bounded = SegmentQP(21, q6_max=cap).solve(up.model, up.data, q, qd, u, dt, dx_start,
                                              np.zeros(14))
    assert bounded.ok and bounded.method == "osqp"
    assert np.all(np.abs(q[5, inner] + bounded.dq[5, inner]) <= limit + 1e-4)
    assert abs(bounded.dqd[5, 0] - dx_start[12]) < 1e-9  # the fixed start (4.68c) kept


def test_interpolate_on_knots_reproduces_a_cubic_and_the_ends() -> None:
    """On the knots of a fitted segment a cubic polynomial is reproduced exactly, and a
    quintic meets both ends exactly and the interior closely."""
    t = np.linspace(0.0, 1.0, 21)
    knots = fit_through_nodes(t, np.zeros(21), 0.0, 0.0).knots
    s = np.linspace(0.0, 1.0, 501)
    cubic = interpolate_on_knots(knots, lambda x: 1.0 - 2.0 * x + 3.0 * x ** 3)
    assert isinstance(cubic, CubicBSpline)
    assert np.abs(cubic(s) - (1.0 - 2.0 * s + 3.0 * s ** 3)).max() < 1e-12
    quintic = interpolate_on_knots(knots, lambda x: np.stack([x ** 5, 1.0 - x ** 5], 1))
    assert np.abs(quintic(np.array([0.0, 1.0])) - [[0.0, 1.0], [1.0, 0.0]]).max() < 1e-14
    assert np.abs(quintic(s)[:, 0] - s ** 5).max() < 1e-4


@pytest.mark.parametrize("channels", [21, 7])
def test_faded_offset_moves_the_start_and_keeps_the_end(channels: int) -> None:
    """delta w(tau) in q (w = 1 at the start, 0 at the end, flat at both), its time
    derivatives in qd and u of a state segment; the end state and the start's velocity
    and acceleration as they were."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 1.0, 21)
    nodes = rng.normal(size=(21, channels))
    seg = Segment("retreat", 3.0, 4.0, fit_through_nodes(t, nodes, np.zeros(channels),
                                                         np.zeros(channels)))
    delta = rng.normal(0.0, 0.05, 7)
    moved = seg.faded_offset(delta)
    ts = np.linspace(seg.t_start, seg.t_end, 401)
    tau = (ts - seg.t_start) / seg.duration
    w = 1.0 - tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    w1 = -30.0 * tau ** 2 * (1.0 - tau) ** 2 / seg.duration
    w2 = -60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / seg.duration ** 2
    (q0, qd0, u0), (q1, qd1, u1) = seg.sample(ts), moved.sample(ts)
    scale = np.abs(delta).max()
    np.testing.assert_allclose(q1 - q0, np.outer(delta, w), atol=2e-5 * scale)
    np.testing.assert_allclose(qd1 - qd0, np.outer(delta, w1), atol=2e-4 * scale)
    # a position-only segment's acceleration is the interpolant's second derivative: the
    # cubic's error against the quintic fade is largest there (1.1 % of delta at T = 4 s)
    np.testing.assert_allclose(u1 - u0, np.outer(delta, w2),
                               atol=(1e-12 if channels == 21 else 2e-2) * scale)
    a, b = seg.evaluate(seg.t_start), moved.evaluate(seg.t_start)
    np.testing.assert_allclose(b[0] - a[0], delta, atol=1e-12)
    if channels == 21:  # the state channels themselves: exact at the ends
        np.testing.assert_allclose(b[1], a[1], atol=1e-12)
        np.testing.assert_allclose(b[2], a[2], atol=1e-12)
    # the end state exactly (a position-only segment: its position; its derivatives are
    # the interpolant's, within the sampled tolerances above)
    for k in range(3 if channels == 21 else 1):
        np.testing.assert_allclose(moved.evaluate(seg.t_end)[k], seg.evaluate(seg.t_end)[k],
                                   atol=1e-12)


def test_a_short_fade_only_changes_the_first_part() -> None:
    """Over half of the segment: delta at the start, the fade w in between and nothing
    after, within the interpolation's error (docstring of ``faded_offset``)."""
    t = np.linspace(0.0, 1.0, 21)
    nodes = np.random.default_rng(5).normal(size=(21, 21))
    seg = Segment("retreat", 1.0, 4.0, fit_through_nodes(t, nodes, np.zeros(21),
                                                         np.zeros(21)))
    delta = np.full(7, 0.04)
    moved = seg.faded_offset(delta, 0.5)
    np.testing.assert_allclose(moved.evaluate(1.0)[0] - seg.evaluate(1.0)[0], delta,
                               atol=1e-12)
    ts = np.linspace(1.0, 5.0, 801)
    tau = np.clip((ts - 1.0) / 2.0, 0.0, 1.0)  # the fade over the first 2 s
    w = 1.0 - tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    w1 = -30.0 * tau ** 2 * (1.0 - tau) ** 2 / 2.0
    w2 = -60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / 4.0
    (q0, qd0, u0), (q1, qd1, u1) = seg.sample(ts), moved.sample(ts)
    np.testing.assert_allclose(q1 - q0, np.outer(delta, w), atol=2.5e-4 * 0.04)
    np.testing.assert_allclose(qd1 - qd0, np.outer(delta, w1), atol=0.01 * 0.04)  # [rad/s]
    np.testing.assert_allclose(u1 - u0, np.outer(delta, w2), atol=0.2 * 0.04)  # [rad/s^2]
    after = ts >= 3.2  # past the fade (and the knot span its end lies in)
    np.testing.assert_allclose(q1[:, after], q0[:, after], atol=2.5e-4 * 0.04)
    with pytest.raises(Exception, match="fraction"):
        seg.faded_offset(delta, 0.0)


def test_the_wire_offset_fades_faster_where_the_retreat_folds_the_wrist(planned) -> None:
    """Segment 1 ending 2.5 deg further into the fold than segments 2, 3 start (the
    seed-9 case): the retreat faded over its whole length would pass the wrist bound,
    so a shorter fade goes out, inside it; with only the whole-length fade the moved
    segments are refused (the positive control)."""
    from services.planner.online.updater import joint_offset

    H = random_object_pose(FOLDING_SEED)
    up = OnlineUpdater()
    up.reset(outcome_to_plan(planned(FOLDING_SEED), "t", 1, 2.0), H)
    segs = dict(up.segments)
    r = segs["retreat"]
    peak = float(np.abs(r.sample(np.arange(r.t_start, r.t_end, 0.01))[0][5]).max())
    assert peak > CAP - np.radians(0.1)  # the planned retreat bends q6 to the bound
    gap = np.zeros(7)
    gap[5] = np.radians(2.5) * np.sign(r.evaluate(r.t_start)[0][5])
    segs["approach"] = segs["approach"].offset(joint_offset(segs["approach"], gap))
    sent = {s.name: s for s in up.continuous(segs)}
    assert up.wire_offsets_refused == 0
    wr = sent["retreat"]
    assert wr is not r
    np.testing.assert_allclose(wr.evaluate(wr.t_start)[0] - r.evaluate(r.t_start)[0], gap,
                               atol=1e-9)
    q6 = wr.sample(np.arange(wr.t_start, wr.t_end, 0.01))[0][5]
    assert np.abs(q6).max() <= max(CAP, peak) + 2e-4
    whole = r.faded_offset(gap)  # the whole-length fade breaks the bound
    assert np.abs(whole.sample(np.arange(r.t_start, r.t_end, 0.01))[0][5]).max() > peak
    up.FADE_FRACTIONS = (1.0,)
    again = {s.name: s for s in up.continuous(segs)}
    assert up.wire_offsets_refused == 1
    assert again["retreat"] is r and again["grasp"] is segs["grasp"]


def test_the_ik_refuses_a_solution_that_folds_the_wrist_beyond_its_bound() -> None:
    """hand_ik with q6_max: the solution nearest q_ref at |q6| = 110 deg is refused
    (not searched past); without the bound, or with a wider one, it is returned; the
    online updater's IK allows its reference's own fold but not a further one."""
    from models.robot import Robot
    from services.planner.errors import IKError
    from services.planner.ik import hand_ik

    robot = Robot()
    q = np.radians([10.0, 40.0, -5.0, -70.0, 15.0, 110.0, 20.0])
    H = robot.fk(q, "hand")
    np.testing.assert_allclose(hand_ik(H, q), q, atol=1e-9)
    with pytest.raises(IKError, match="folds the wrist"):
        hand_ik(H, q, q6_max=CAP)
    np.testing.assert_allclose(hand_ik(H, q, q6_max=np.radians(111.0)), q, atol=1e-9)
    up = OnlineUpdater()
    np.testing.assert_allclose(up._ik(H, q), q, atol=1e-9)  # the reference is there
    q_ref = q.copy()
    q_ref[5] = np.radians(100.0)
    with pytest.raises(IKError, match="folds the wrist"):
        up._ik(H, q_ref)


def test_the_wire_offset_speed_check_counts_only_a_fades_added_speed() -> None:
    """The swing moved by a constant offset keeps its own speeds, also where the plan is
    faster than the limit between nodes: it is inside; a fade whose added speed passes
    the limit is not."""
    from models.params import LIMITS
    from services.planner.online.verify import offset_within_bounds

    t = np.linspace(0.0, 1.0, 21)
    qd_max = np.asarray(LIMITS.qd_max)
    nodes = np.zeros((21, 21))  # q at 0 (the channels are independent here)
    nodes[:, 7:14] = 1.01 * qd_max  # the plan 1 % over the limit (between nodes, say)
    seg = Segment("grasp", 0.0, 4.0, fit_through_nodes(t, nodes, np.zeros(21), np.zeros(21)))
    from services.planner.online.updater import joint_offset

    moved = seg.offset(joint_offset(seg, np.full(7, 0.01)))
    assert offset_within_bounds(moved, seg, 0.0, None)
    faded = seg.faded_offset(np.full(7, -0.5))  # adds up to 0.23 rad/s along +qd
    assert not offset_within_bounds(faded, seg, 0.0, None)
    assert offset_within_bounds(seg.faded_offset(np.full(7, 0.5)), seg, 0.0, None)  # slower
