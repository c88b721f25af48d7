"""The planner's moving target (issue 17): (4.44) and (4.30) built for an object moving
at a constant velocity, the fixed point on T1, the online loop's prediction and the
swing update that carries a changed velocity. Deterministic."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from models.camera import image_margin, project
from models.grasp_object import GRASP_POINT_OBJECT, random_object_pose
from models.hand import finger_points
from models.params import CAMERA, LIMITS
from services.planner.config import PlannerConfig
from services.planner.messages import outcome_to_plan, pose_from_matrix
from services.planner.moving import (
    MovingTarget,
    aim,
    observation,
    plan_for_moving_target,
    pose_at,
    velocity_at,
)
from services.planner.online import OnlineUpdater
from services.planner.planner import OfflinePlanner
from services.planner.verify import sample_segment

VELOCITY = np.array([0.03, -0.02, 0.0])  # [m/s] a conveyor-like motion in the base's x-y
T_START = 2.0  # [s]


@pytest.fixture(scope="module")
def moving_planner() -> OfflinePlanner:
    """The planner service's build for a moving target (one build for the module)."""
    return OfflinePlanner(PlannerConfig.moving())


@pytest.fixture(scope="module")
def moving_plan(moving_planner: OfflinePlanner):
    """Pose 1 at the grasp time, moving at VELOCITY: its outcome."""
    out = moving_planner.plan(random_object_pose(1), object_velocity=VELOCITY)
    assert out.success, out.reason
    return out


def _grasp_point(planner: OfflinePlanner, q: np.ndarray, q_h: np.ndarray) -> np.ndarray:
    H = planner.robot.fk(q, "hand")
    return H[:3, 3] + H[:3, :3] @ finger_points(q_h)["G"]


def test_at_zero_velocity_the_moving_problems_plan_as_the_still_ones(planned) -> None:
    """(4.44) and (4.30) built for a moving target, at v_o = 0 and the still planner's
    margins, give the still planner's plan."""
    moving_planner = OfflinePlanner(PlannerConfig(moving_target=True))
    for seed in (1, 3):
        still = planned(seed)
        moving = moving_planner.plan(random_object_pose(seed), object_velocity=np.zeros(3))
        assert still.success and moving.success
        np.testing.assert_allclose(moving.durations, still.durations, rtol=0, atol=1e-9)
        for seg in ("approach", "grasp", "retreat"):
            np.testing.assert_allclose(moving.nodes[seg]["q"], still.nodes[seg]["q"],
                                       atol=1e-8)


def test_the_swing_carries_the_grasp_point_with_the_object(moving_planner: OfflinePlanner,
                                                            moving_plan) -> None:
    """At every sample of segment 2, G is at the moving object's grasp point g + v t
    (within the (4.30e) band and the spline's error); a plan for the still object would
    be v T2 = 18 mm off at the end (the control)."""
    out = moving_plan
    T2 = out.durations[1]
    t, q, _, _ = sample_segment(out.splines["grasp"], T2)
    _, q_h, _, _ = sample_segment(out.splines["fingers"], T2)
    g0 = out.object_pose[:3, :3] @ GRASP_POINT_OBJECT + out.object_pose[:3, 3]
    err = [np.linalg.norm(_grasp_point(moving_planner, q[i], q_h[i]) - (g0 + VELOCITY * t[i]))
           for i in range(len(t))]
    assert max(err) < 1.5e-3, max(err)
    assert np.linalg.norm(VELOCITY) * T2 > 10 * max(err)
    assert out.verification.ok, out.verification.summary()


def test_the_approach_keeps_the_moving_object_in_view_and_ends_at_its_grasp_point(
        moving_planner: OfflinePlanner, moving_plan) -> None:
    """(4.36) at every sample of segment 1 for the object origin where it is at that
    time, d_0^o(T1) + v (t - T1), checked here with the kinematics and the pinhole model;
    at T1, G is at the grasp point of the pose the plan was made for."""
    out = moving_plan
    T1 = out.durations[0]
    t, q, _, _ = sample_segment(out.splines["approach"], T1)
    d_o = out.object_pose[:3, 3]
    margins = []
    for i in range(0, len(t), 10):
        H_c = moving_planner.robot.fk(q[i], "camera")
        p_c = H_c[:3, :3].T @ (d_o + VELOCITY * (t[i] - T1) - H_c[:3, 3])
        margins.append(image_margin(project(p_c[None, :], CAMERA), LIMITS.image_min,
                                    LIMITS.image_max)[0])
    assert min(margins) >= -0.5, min(margins)  # [px] spline between nodes
    g = out.object_pose[:3, :3] @ GRASP_POINT_OBJECT + d_o
    G = _grasp_point(moving_planner, q[-1], np.asarray(moving_planner.q_h0))
    assert np.linalg.norm(G - g) < 1.5e-3


def test_a_velocity_needs_the_moving_problems(offline_planner: OfflinePlanner) -> None:
    with pytest.raises(ValueError, match="moving_target"):
        offline_planner.plan(random_object_pose(1), object_velocity=VELOCITY)


def _target(v=VELOCITY, stamp=1.0) -> MovingTarget:
    return MovingTarget.of(random_object_pose(2), v, None, stamp)


def test_pose_at_predicts_forward_and_never_back() -> None:
    tgt = _target()
    H = pose_at(tgt, 3.5)
    np.testing.assert_allclose(H[:3, 3], tgt.transform_object_to_base[:3, 3] + 2.5 * VELOCITY,
                               atol=1e-12)
    np.testing.assert_allclose(pose_at(tgt, 0.2), tgt.transform_object_to_base, atol=1e-12)


def test_a_turning_target_is_aimed_along_its_arc_with_its_velocity_then() -> None:
    """A constant-turn estimate (circular 3 cm/s on 0.25 m): pose_at runs on the arc,
    velocity_at turns v; the offline plan gets the velocity at its grasp time and the
    online loop's aim the one at its grasp time; the turn rate comes from the message."""
    H0 = random_object_pose(2)
    v, omega = np.array([0.03, 0.0, 0.0]), 0.12
    msg = SimpleNamespace(pose_obj_in_base=pose_from_matrix(H0), linear_velocity=list(v),
                          angular_velocity=None, turn_rate=omega)
    tgt = observation(msg, 1.0, moving=True)
    assert tgt.turn_rate == omega
    a = omega * 4.0
    centre = H0[:3, 3] + [0.0, 0.25, 0.0]
    np.testing.assert_allclose(pose_at(tgt, 5.0)[:3, 3],
                               centre + [0.25 * np.sin(a), -0.25 * np.cos(a), 0.0], atol=1e-9)
    np.testing.assert_allclose(velocity_at(tgt, 5.0), [0.03 * np.cos(a), 0.03 * np.sin(a), 0.0],
                               atol=1e-12)
    np.testing.assert_array_equal(velocity_at(tgt, 0.5), v)  # never back
    H_aim, v_aim = aim(tgt, 5.0)
    np.testing.assert_allclose(H_aim, pose_at(tgt, 5.0), atol=1e-12)
    np.testing.assert_allclose(v_aim, velocity_at(tgt, 5.0), atol=1e-12)
    seen = []

    def plan(H, vel, t1_min):
        seen.append(vel)
        return SimpleNamespace(success=True, durations=(LIMITS.t1_range[0], 0.5, 4.0))

    plan_for_moving_target(plan, tgt, T_START)
    np.testing.assert_allclose(seen[0], velocity_at(tgt, T_START + LIMITS.t1_range[0]),
                               atol=1e-12)
    assert np.linalg.norm(seen[0] - v) > 1e-3  # turned, not the estimate's


def test_the_plan_is_made_again_for_the_solved_t1() -> None:
    """T1 is a decision of (4.44): a second plan aims at the pose at t_start + T1
    solved; a second plan that fails leaves the first; a T1 at the guess needs none."""
    tgt = _target()
    calls = []

    def plan(H, v, t1_min, t1=4.6, ok=(True, True)):
        assert t1_min is None  # reachable at the guess: (4.44)'s own bound
        calls.append(H[:3, 3].copy())
        return SimpleNamespace(success=ok[len(calls) - 1], durations=(t1, 0.5, 4.0))

    out, H, runs = plan_for_moving_target(plan, tgt, T_START)
    assert runs == 2 and out.success
    np.testing.assert_allclose(calls[0], pose_at(tgt, T_START + LIMITS.t1_range[0])[:3, 3])
    np.testing.assert_allclose(calls[1], pose_at(tgt, T_START + 4.6)[:3, 3])
    np.testing.assert_allclose(H[:3, 3], calls[1])
    calls.clear()
    out, H, runs = plan_for_moving_target(
        lambda H, v, t1: plan(H, v, t1, ok=(True, False)), tgt, T_START)
    assert runs == 2 and out.success
    np.testing.assert_allclose(H[:3, 3], calls[0])  # the first plan's pose
    calls.clear()
    _, _, runs = plan_for_moving_target(
        lambda H, v, t1_min: plan(H, v, t1_min, t1=LIMITS.t1_range[0]), tgt, T_START)
    assert runs == 1


def _unreachable() -> SimpleNamespace:
    return SimpleNamespace(success=False, attempts=0, unreachable_grasps=3, durations=(0, 0, 0))


def test_an_unreachable_grasp_time_is_scanned_later_until_one_plans() -> None:
    """No grasp reachable at the guess: later grasp times are tried in steps of
    T1_SCAN_STEP_S, each planned with T1 >= it, and the first that plans is kept; its
    fixed point keeps that bound. One that fails for another reason ends the scan."""
    tgt = _target()
    reach_from = T_START + 3.1  # [s sim] the predicted pose comes into reach then
    calls = []

    def plan(H, v, t1_min):
        t = tgt.stamp + (H[:3, 3] - tgt.transform_object_to_base[:3, 3])[0] / VELOCITY[0]
        calls.append((round(t - T_START, 6), t1_min))
        if t < reach_from - 1e-9:
            return _unreachable()
        return SimpleNamespace(success=True, attempts=1, unreachable_grasps=0,
                               durations=(max(t1_min or 0.0, 2.0) + 0.2, 0.5, 4.0))

    out, H, runs = plan_for_moving_target(plan, tgt, T_START, 2.0)
    assert out.success
    # 2.0 (guess), 2.25 ... 3.0 out of reach, 3.25 plans; then the fixed point at the
    # solved 3.45 s with the same bound
    assert [c[0] for c in calls] == [2.0, 2.25, 2.5, 2.75, 3.0, 3.25, 3.45]
    assert calls[0][1] is None and calls[5][1] == 3.25 and calls[6][1] == 3.25
    assert runs == 7
    np.testing.assert_allclose(H[:3, 3], pose_at(tgt, T_START + 3.45)[:3, 3])
    failed = SimpleNamespace(success=False, attempts=2, unreachable_grasps=0,
                             durations=(0, 0, 0))
    out, _, runs = plan_for_moving_target(
        lambda H, v, t1: _unreachable() if t1 is None else failed, tgt, T_START, 2.0)
    assert out is not failed and not out.success and runs == 2  # the guess's failure
    out, _, runs = plan_for_moving_target(lambda H, v, t1: _unreachable(), tgt, T_START, 2.0)
    assert not out.success and runs == 1 + len(np.arange(2.25, LIMITS.t1_range[1], 0.25))


def test_the_planner_keeps_a_chosen_t1_bound(moving_planner: OfflinePlanner,
                                             moving_plan) -> None:
    """``plan(t1_min=...)`` bounds T1 of (4.44) from below (the time-optimal T1 ends
    on it) and still verifies."""
    free_t1 = moving_plan.durations[0]
    out = moving_planner.plan(moving_plan.object_pose, object_velocity=VELOCITY,
                              t1_min=free_t1 + 0.8)
    assert out.success, (out.failed_problem, out.reason)
    assert free_t1 + 0.8 - 1e-6 <= out.durations[0] <= free_t1 + 0.8 + 0.05
    with pytest.raises(ValueError, match="upper bound"):
        moving_planner.plan(moving_plan.object_pose, object_velocity=VELOCITY,
                            t1_min=LIMITS.t1_range[1])


def test_the_online_loop_aims_an_estimate_with_a_velocity_at_the_grasp_time() -> None:
    H = random_object_pose(2)
    msg = SimpleNamespace(pose_obj_in_base=pose_from_matrix(H), linear_velocity=list(VELOCITY),
                          angular_velocity=None)
    still = observation(msg, 1.0, moving=False)
    assert isinstance(still, np.ndarray)
    assert aim(still, 9.0)[1] is None
    moving = observation(msg, 1.0, moving=True)
    H_aim, v = aim(moving, 5.0)
    np.testing.assert_allclose(H_aim[:3, 3], H[:3, 3] + 4.0 * VELOCITY, atol=1e-9)
    np.testing.assert_array_equal(v, VELOCITY)
    no_velocity = SimpleNamespace(pose_obj_in_base=msg.pose_obj_in_base, linear_velocity=None)
    assert isinstance(observation(no_velocity, 1.0, moving=True), np.ndarray)


def test_a_changed_velocity_moves_the_swing_by_its_change_over_t2(
        moving_planner: OfflinePlanner, moving_plan) -> None:
    """An approach update with the same grasp-time pose but a velocity faster by dv;
    the grasp update then moves the swing's end hand pose by dv T2 (the object is dv T2
    further on when the fingers have closed) and its hand velocity by dv."""
    out = moving_plan
    plan = outcome_to_plan(out, "t", 1, T_START)
    up = OnlineUpdater()
    up.reset(plan, out.object_pose, VELOCITY)
    dv = np.array([0.0, 0.01, 0.0])
    a = up.update_approach(out.object_pose, T_START + 0.5, velocity=VELOCITY + dv)
    assert a.ok, a.reason
    up.commit(a)
    assert up.grasp_pending
    g_old = up.segments["grasp"]
    gr = up.update_grasp_retreat(T_START + 0.6)
    assert gr.ok, gr.reason
    g_new = gr.segments["grasp"]
    q_old = g_old.sample(np.array([g_old.t_end]))[0][:, 0]
    q_new = g_new.sample(np.array([g_new.t_end]))[0][:, 0]
    shift = (moving_planner.robot.fk(q_new, "hand")[:3, 3]
             - moving_planner.robot.fk(q_old, "hand")[:3, 3])
    T2 = g_old.duration
    np.testing.assert_allclose(shift, dv * T2, atol=1e-3)
    # and it ends moving with the object: its hand velocity changed by dv too
    qd_old = g_old.sample(np.array([g_old.t_end]))[1][:, 0]
    qd_new = g_new.sample(np.array([g_new.t_end]))[1][:, 0]
    robot = moving_planner.robot
    dv_hand = (robot.jacobian(q_new, "hand")[:3] @ qd_new
               - robot.jacobian(q_old, "hand")[:3] @ qd_old)
    np.testing.assert_allclose(dv_hand, dv, atol=1.5e-3)
    up.commit(gr)
    assert not up.grasp_pending


@pytest.mark.parametrize("dp, rot_deg", [(0.04, 0.0), (0.03, 5.0)])
def test_a_large_move_of_the_swing_is_tracked_after_relinearising(
        moving_plan, monkeypatch, dp: float, rot_deg: float) -> None:
    """A grasp-time pose moved by centimetres (a moving object's approach updates):
    one linearisation about the planned swing misses the tracking band (the QP is
    infeasible with RELINEARISE_BAND = 1, i.e. without re-linearising); re-linearised,
    the swing's end reaches the moved hand pose within the band."""
    from scipy.spatial.transform import Rotation

    import services.planner.online.updater as updater_module

    out = moving_plan
    band = updater_module.RELINEARISE_BAND
    plan = outcome_to_plan(out, "t", 1, T_START)
    H = out.object_pose.copy()
    H[:3, 3] += [dp, -dp / 2, 0.0]
    H[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.deg2rad(rot_deg)]).as_matrix() @ H[:3, :3]

    def grasp_update(band: float):
        monkeypatch.setattr(updater_module, "RELINEARISE_BAND", band)
        up = OnlineUpdater()
        up.reset(plan, out.object_pose, VELOCITY)
        a = up.update_approach(H, T_START + 0.5, velocity=VELOCITY)
        assert a.ok, a.reason
        up.commit(a)
        return up, up.update_grasp_retreat(T_START + 0.6)

    _, once = grasp_update(1.0)
    assert not once.ok and once.failure == "qp"
    up, gr = grasp_update(band)
    assert gr.ok, gr.reason
    g_old, g_new = up.segments["grasp"], gr.segments["grasp"]
    dH = H @ np.linalg.inv(out.object_pose)
    robot = up.robot
    for t in np.linspace(g_old.t_start, g_old.t_end, 6):
        target = dH @ robot.fk(g_old.evaluate(t)[0], "hand")
        got = robot.fk(g_new.evaluate(t)[0], "hand")
        assert np.linalg.norm(got[:3, 3] - target[:3, 3]) < 6e-3  # band 5 mm + spline


def test_the_moving_planner_approaches_faster_than_table_a8(moving_plan) -> None:
    """PlannerConfig.moving(): T1 from MOVING_T1_MIN_S (the still planner: Table A.8's
    4 s), and the time-optimal (4.44) uses it (measured 2.37-2.58 s at 5 cm/s)."""
    from services.planner.config import MOVING_T1_MIN_S

    assert PlannerConfig().t1_lower() == LIMITS.t1_range[0] == 4.0
    assert PlannerConfig.moving().t1_lower() == MOVING_T1_MIN_S
    T1 = moving_plan.durations[0]
    assert MOVING_T1_MIN_S - 1e-6 <= T1 < LIMITS.t1_range[0]
