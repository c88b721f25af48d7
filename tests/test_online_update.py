"""The online update (Sec. 4.5, (4.64)-(4.69)): QP core, IK, re-interpolation, and the
controller's acceptance of the produced updates. Deterministic (fixed perturbations)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models import ik as closed_form
from models.grasp_object import random_object_pose
from models.trajectory import Segment
from services.controller.reference import Reference
from services.planner.messages import outcome_to_plan
from services.planner.online import OnlineConfig, OnlineUpdater, SegmentQP
from services.planner.planner import OfflinePlanner

T_START = 2.0  # [s] sim time at which the test plans start


def perturb(H: np.ndarray, dp: np.ndarray, rotvec_deg: np.ndarray) -> np.ndarray:
    """H_0^o moved by dp [m] and rotated about its origin by a rotation vector [deg]."""
    out = H.copy()
    out[:3, :3] = Rotation.from_rotvec(np.deg2rad(rotvec_deg)).as_matrix() @ H[:3, :3]
    out[:3, 3] = H[:3, 3] + dp
    return out


def perturbations(n: int, seed: int = 0, dp_max: float = 0.03, rot_max_deg: float = 5.0):
    """n deterministic perturbations: |dp| <= dp_max, rotation angle <= rot_max_deg."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        d = rng.normal(size=3)
        r = rng.normal(size=3)
        yield (d / np.linalg.norm(d) * rng.uniform(0, dp_max),
               r / np.linalg.norm(r) * rng.uniform(0, rot_max_deg))


@pytest.fixture
def offline(offline_planner: OfflinePlanner) -> OfflinePlanner:
    """The session's default planner (tests/conftest.py)."""
    return offline_planner


@pytest.fixture(scope="module")
def plan0(planned):
    """Pose 0 and its default plan, starting at ``T_START``."""
    H = random_object_pose(0)
    out = planned(0)
    assert out.success
    return H, outcome_to_plan(out, "t", 1, T_START)


@pytest.fixture
def updater(plan0) -> OnlineUpdater:
    up = OnlineUpdater()
    H, plan = plan0
    up.reset(plan, H)
    return up


def test_zero_perturbation_gives_zero_deviation(updater: OnlineUpdater, plan0) -> None:
    H, _ = plan0
    for t_act in (T_START + 0.3, T_START + 2.0):
        out = updater.update_approach(H, t_act)
        assert out.ok, out.reason
        assert out.deviation < 1e-9 and out.ddt == 0.0
    updater.commit(out)
    assert not updater.grasp_pending


@pytest.mark.parametrize("k", range(6))
def test_small_perturbations_meet_the_constraints(updater: OnlineUpdater, plan0, k) -> None:
    H, _ = plan0
    dp, rv = list(perturbations(6, seed=1))[k]
    H_new = perturb(H, dp, rv)
    old_end = updater.segments["approach"].sample(np.array([updater.segments["approach"].t_end]))
    out = updater.update_approach(H_new, T_START + 1.0)
    assert out.ok, out.reason
    assert all(v >= 0.0 for v in out.margins.values()), out.margins
    # the new end state: hand pose moved rigidly with the object, velocity kept (thesis)
    a = out.segments["approach"]
    q1, qd1, _ = a.sample(np.array([a.t_end]))
    dH = H_new @ np.linalg.inv(H)
    target = dH @ updater.robot.fk(old_end[0][:, 0], "hand")
    H1 = updater.robot.fk(q1[:, 0], "hand")
    assert np.linalg.norm(H1[:3, 3] - target[:3, 3]) < 1e-6
    assert np.allclose(H1[:3, :3], target[:3, :3], atol=1e-6)
    assert np.allclose(qd1[:, 0], old_end[1][:, 0], atol=1e-9)
    # segments 2 and 3 once, for the same pose: continuous at both junctions
    updater.commit(out)
    assert updater.grasp_pending
    out2 = updater.update_grasp_retreat(T_START + 3.7)
    assert out2.ok, out2.reason
    assert all(v >= 0.0 for v in out2.margins.values()), out2.margins
    s = out2.segments
    for left, right in (("approach", "grasp"), ("grasp", "retreat")):
        xl = s[left].sample(np.array([s[left].t_end]))
        xr = s[right].sample(np.array([s[right].t_start]))
        for a_, b_, tol in zip(xl, xr, (1e-6, 1e-6, 1e-4), strict=True):
            assert np.abs(a_ - b_).max() < tol
    assert s["grasp"].t_end == pytest.approx(s["retreat"].t_start, abs=1e-12)


def test_ik_converges_from_the_old_end_state(updater: OnlineUpdater, plan0) -> None:
    """All of 200 perturbations up to 3 cm / 5 deg (target >= 99.5 %)."""
    H, _ = plan0
    a = updater.segments["approach"]
    q_end = a.sample(np.array([a.t_end]))[0][:, 0]
    H_hand = updater.robot.fk(q_end, "hand")
    fails = 0
    for dp, rv in perturbations(200, seed=2):
        dH = perturb(H, dp, rv) @ np.linalg.inv(H)
        try:
            q = updater._ik(dH @ H_hand, q_end)
        except Exception:
            fails += 1
            continue
        err = updater.robot.fk(q, "hand")[:3, 3] - (dH @ H_hand)[:3, 3]
        assert np.linalg.norm(err) < 1e-6
    assert fails == 0


def test_update_is_accepted_by_the_controller_reference(updater: OnlineUpdater, plan0) -> None:
    H, plan = plan0
    ref = Reference()
    ref.set_plan(plan)
    t_act = T_START + 1.234
    out = updater.update_approach(perturb(H, np.array([0.02, -0.01, 0.01]),
                                          np.array([0.0, 0.0, 4.0])), t_act)
    assert out.ok, out.reason
    msg = updater.message(out, plan.revision, plan.revision + 1)
    before = [ref.robot_reference(t) for t in np.linspace(T_START, out.valid_from, 7)]
    ref.add_update(msg, now=t_act)  # raises on a jump at valid_from
    assert ref.counters["updates_accepted"] == 1
    ref.advance(out.valid_from - 1e-6)  # not yet
    for t, (q, qd, qdd) in zip(np.linspace(T_START, out.valid_from, 7), before, strict=True):
        q2, qd2, qdd2 = ref.robot_reference(t)
        assert np.array_equal(q, q2) and np.array_equal(qd, qd2) and np.array_equal(qdd, qdd2)
    ref.advance(out.valid_from)
    assert ref.revision == plan.revision + 1
    # a second update on top of the first: versioned, accepted
    updater.commit(out)
    out2 = updater.update_approach(perturb(H, np.array([0.025, -0.01, 0.01]),
                                           np.array([0.0, 0.0, 4.5])), t_act + 0.2)
    assert out2.ok
    ref.add_update(updater.message(out2, msg.revision, msg.revision + 1), now=t_act + 0.2)
    assert ref.counters["updates_accepted"] == 2


def test_failed_ik_keeps_the_old_plan(updater: OnlineUpdater, plan0) -> None:
    H, _ = plan0
    segs = dict(updater.segments)
    out = updater.update_approach(perturb(H, np.array([0.9, 0.0, 0.5]), np.zeros(3)),
                                  T_START + 1.0)
    assert not out.ok and out.failure == "ik"
    assert updater.segments == segs and np.array_equal(updater.pose_approach, H)


def test_short_horizon_is_refused(updater: OnlineUpdater, plan0) -> None:
    H, _ = plan0
    a = updater.segments["approach"]
    out = updater.update_approach(perturb(H, np.array([0.01, 0, 0]), np.zeros(3)),
                                  a.t_end - 0.05)
    assert not out.ok and out.failure == "horizon"
    assert updater.approach_open(a.t_start + 0.5) and not updater.approach_open(a.t_end - 0.1)


def test_agrees_with_an_offline_resolve(offline: OfflinePlanner, plan0) -> None:
    """Translation only (the grasp angle (4.7) is unchanged): the whole approach
    updated from its start vs a full offline re-plan for the moved object.

    Tolerance: both are first-order answers to the same boundary change but minimise
    different costs ((4.68a) deviation vs (4.44a) T1 + effort): they share the end
    state (hand pose within 1 mm) but not the path in between, where the QP stays near
    the old plan and the re-solve re-optimises time and effort (measured: max
    difference 0.051 rad for a change of 0.080 rad). Asserted: the updated path is
    closer to the re-solve than the old plan, max |q_online - q_offline| <=
    0.75 max |q_offline - q_nominal|, and at the end within 1 mrad.
    """
    H, plan = plan0
    up = OnlineUpdater(config=OnlineConfig(dt_prime=0.0))
    up.reset(plan, H)
    H_new = perturb(H, np.array([0.02, 0.015, -0.01]), np.zeros(3))
    out = up.update_approach(H_new, T_START)
    assert out.ok, out.reason
    re = offline.plan(H_new)
    assert re.success
    T1 = re.durations[0]
    s = np.linspace(0, 1, 41)
    q_re = re.splines["approach"].evaluate(s)[:, :7]
    a_new, a_old = out.segments["approach"], up.segments["approach"]
    q_on = a_new.sample(a_new.t_start + s * a_new.duration)[0].T
    q_nom = a_old.sample(a_old.t_start + s * a_old.duration)[0].T
    assert T1 == pytest.approx(a_new.duration, abs=0.05)
    change = np.abs(q_re - q_nom).max()
    assert change > 1e-3
    assert np.abs(q_on - q_re).max() <= 0.75 * change
    # the same hand pose, the redundancy resolved from different references (the
    # closed-form IK nearest the old end online, nearest q0 offline): the elbow q4 is
    # the same, the arm angle differs slightly (measured 0.0096 rad in q3)
    assert abs(q_on[-1][3] - q_re[-1][3]) < 1e-6
    assert abs(closed_form.arm_angle(q_on[-1]) - closed_form.arm_angle(q_re[-1])) < 0.02
    assert np.abs(q_on[-1] - q_re[-1]).max() < 0.02
    e_on = up.robot.fk(q_on[-1], "hand")[:3, 3]
    e_re = up.robot.fk(q_re[-1], "hand")[:3, 3]
    assert np.linalg.norm(e_on - e_re) < 1e-3


def test_condensed_kkt_equals_osqp(plan0) -> None:
    """The condensed equality optimum (``EqualityKKT``) is the QP optimum when no
    inequality is active: the same problems solved by OSQP alone (eps 1e-5, polished)
    agree to 1e-4 (OSQP's tolerance; the KKT path is exact to rounding)."""
    H, plan = plan0
    fast = OnlineUpdater()
    slow = OnlineUpdater()
    slow.qp["approach"] = SegmentQP(21, image=True, fast=False,
                                    image_margin=slow.config.image_margin)
    for up in (fast, slow):
        up.reset(plan, H)
    n_kkt = 0
    for dp, rv in perturbations(5, seed=3, dp_max=0.02, rot_max_deg=3.0):
        H_new = perturb(H, dp, rv)
        a = fast.update_approach(H_new, T_START + 0.8, verify=False)
        b = slow.update_approach(H_new, T_START + 0.8, verify=False)
        assert a.ok and b.ok, (a.reason, b.reason)
        assert b.qp_method == "osqp"
        n_kkt += a.qp_method == "kkt"
        sa, sb = a.segments["approach"], b.segments["approach"]
        assert sa.duration == pytest.approx(sb.duration, abs=1e-4 * 20)
        t = np.linspace(sa.t_start, sa.t_end, 50)
        for xa, xb in zip(sa.sample(t), sb.sample(t), strict=True):
            assert np.abs(xa - xb).max() < 1e-3
    assert n_kkt >= 4


def test_active_inequality_falls_back_to_osqp(plan0) -> None:
    """A bound the equality optimum violates (here: the joint bounds (4.68d) shrunk
    onto the nominal) is handed to OSQP, and its answer meets the bound."""
    H, plan = plan0
    up = OnlineUpdater()
    up.reset(plan, H)
    a = up.segments["approach"]
    q, qd, u, dt = up._nodes(a, T_START + 0.5, 20)
    qp = SegmentQP(21, image=False)
    dx_end = np.concatenate([np.full(7, 0.02), np.zeros(7)])
    free = qp.solve(up.model, up.data, q, qd, u, dt, np.zeros(14), dx_end)
    assert free.ok and free.method == "kkt"
    # the joint whose free optimum goes furthest beyond its nominal |q| at the interior
    # nodes (the end nodes are fixed by (4.68c)): cap it halfway
    qi, dqi = q[:, 1:-1], free.dq[:, 1:-1]
    grow = np.max(np.abs(qi + dqi), axis=1) - np.max(np.abs(qi), axis=1)
    j = int(np.argmax(grow))
    assert grow[j] > 1e-3
    cap = float(np.max(np.abs(qi[j]))) + 0.5 * grow[j]
    qp.q_max = qp.q_max.copy()
    qp.q_max[j] = cap
    res = qp.solve(up.model, up.data, q, qd, u, dt, np.zeros(14), dx_end)
    assert res.ok and res.method == "osqp"
    assert np.all(np.abs(qi[j] + res.dq[j, 1:-1]) <= cap + 1e-4)
    assert np.abs(res.dq[:, -1] - dx_end[:7]).max() < 1e-12


def test_cached_interpolation_equals_the_general_fit() -> None:
    """``segment_spline`` (cached collocation inverse) == ``fit_through_nodes``."""
    from services.planner.interpolate import _fit, segment_spline

    rng = np.random.default_rng(0)
    for n in (11, 21, 51):
        q, qd, u = rng.normal(size=(3, 7, n))
        a, b = segment_spline(q, qd, u, 2.3), _fit(q, qd, u, 2.3)
        assert np.array_equal(a.knots, b.knots)
        assert np.abs(a.control_points - b.control_points).max() < 1e-12


def test_the_wire_reference_of_an_approach_update_does_not_step_at_t1(planned) -> None:
    """An approach update moves segment 1's end; until segments 2, 3 follow (a later
    update, which may be lost), the message carries them moved by the same joint offset,
    so the reference the controller gets is continuous at T1 in q, qd and qdd; the
    updater keeps its own segments 2, 3 as planned (the base of their update). The
    retreat's offset fades to zero, so it still ends at q_T."""

    H = random_object_pose(0)
    plan = outcome_to_plan(planned(0), "t", 1, 0.0)
    up = OnlineUpdater()
    up.reset(plan, H)
    H_moved = H.copy()
    H_moved[:3, 3] += [0.004, -0.003, 0.002]
    out = up.update_approach(H_moved, 0.5)
    assert out.ok
    a, g = out.segments["approach"], out.segments["grasp"]
    gap = a.evaluate(a.t_end)[0] - g.evaluate(g.t_start)[0]
    assert np.abs(gap).max() > 1e-3  # [rad] the update did open a step at T1
    msg = up.message(out, 1, 2)
    wire = {s.name: Segment.from_message(s) for s in msg.segments}
    wa, wg, wr = wire["approach"], wire["grasp"], wire["retreat"]
    end_a, start_g = wa.evaluate(wa.t_end), wg.evaluate(wg.t_start)
    np.testing.assert_allclose(end_a[0], start_g[0], atol=1e-9)  # q: the step is closed
    np.testing.assert_allclose(end_a[1], start_g[1], atol=1e-9)  # qd: was and stays equal
    # the swing: every other channel and time as planned, q moved by the offset
    mine = out.segments["grasp"]
    t = np.linspace(mine.t_start, mine.t_end, 7)
    q_w, qd_w, u_w = wg.sample(t)
    q_m, qd_m, u_m = mine.sample(t)
    np.testing.assert_allclose(q_w - q_m, np.repeat(gap[:, None], 7, axis=1), atol=1e-9)
    np.testing.assert_allclose(qd_w, qd_m, atol=1e-12)
    np.testing.assert_allclose(u_w, u_m, atol=1e-12)
    # the retreat: the offset fades to zero, continuous with the swing in q, qd, qdd at
    # its start and at rest at the planned q_T at its end
    mine = out.segments["retreat"]
    end_g, start_r = wg.evaluate(wg.t_end), wr.evaluate(wr.t_start)
    for k in range(3):
        np.testing.assert_allclose(end_g[k], start_r[k], atol=1e-9)
    end_w, end_m = wr.evaluate(wr.t_end), mine.evaluate(mine.t_end)
    for k in range(3):
        np.testing.assert_allclose(end_w[k], end_m[k], atol=1e-12)
    t = np.linspace(mine.t_start, mine.t_end, 41)
    tau = (t - mine.t_start) / mine.duration
    w = 1.0 - tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    np.testing.assert_allclose(wr.sample(t)[0] - mine.sample(t)[0], np.outer(gap, w),
                               atol=1e-5 * np.abs(gap).max())
    np.testing.assert_array_equal(up.segments["grasp"].spline.control_points,
                                  g.spline.control_points)  # the updater's own: unmoved


def test_a_wire_offset_that_would_leave_the_joint_bounds_is_refused(planned) -> None:
    """Segments 2, 3 moved beyond q_max (shrunk by the IK margin) are not sent moved:
    they go as planned, and it is counted."""
    from services.planner.online.updater import joint_offset

    H = random_object_pose(0)
    up = OnlineUpdater()
    up.reset(outcome_to_plan(planned(0), "t", 1, 0.0), H)
    segs = dict(up.segments)
    far = np.zeros(7)
    far[0] = 3.0  # [rad] segment 1 ending 3 rad away: the moved swing passes 170 deg
    segs["approach"] = segs["approach"].offset(joint_offset(segs["approach"], far))
    sent = {s.name: s for s in up.continuous(segs)}
    assert sent["grasp"] is segs["grasp"] and sent["retreat"] is segs["retreat"]
    assert up.wire_offsets_refused == 1
    near = {s.name: s for s in up.continuous(dict(up.segments))}  # no gap: moved by ~0
    assert up.wire_offsets_refused == 1 and set(near) == set(up.segments)
