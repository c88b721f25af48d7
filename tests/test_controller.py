"""Controller core: spline reference, update rules, control laws, tracking in the sim."""

from __future__ import annotations

import numpy as np
import pytest

from models import grasp_object
from models.bspline import CubicBSpline
from models.params import SCENARIO
from models.robot import Robot
from models.trajectory import Segment
from schemas.planning import Plan
from services.controller.core import ControllerCore, ControllerError
from services.controller.law import ComputedTorque
from services.controller.reference import Reference
from services.sim.core import SimConfig, SimCore
from tests.controller_plans import joint_move_plan, segment, smooth_nodes, update_from

Q0 = np.asarray(SCENARIO.q0_a)
Q1 = Q0 + np.deg2rad([20.0, 15.0, -10.0, 20.0, 15.0, -20.0, 30.0])


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def test_poly_segment_equals_bspline(robot: Robot) -> None:
    """The exact cubic pieces equal the Cox-de Boor spline of models.bspline (4.63a)."""
    seg = joint_move_plan(Q0, Q1, 0.7, 3.0).segments[0]
    spline = CubicBSpline.from_knots_and_control_points(
        np.asarray(seg.knots), np.asarray(seg.control_points), 3)
    traj = Segment(seg.name, seg.t_start, seg.duration, spline)  # de Boor, vectorised
    poly = Segment.from_message(seg)
    for t in np.random.default_rng(0).uniform(0.7, 3.7, 50):
        p, v, a = poly.evaluate(t)
        np.testing.assert_allclose(p, traj.derivative(t, 0), atol=1e-10)
        np.testing.assert_allclose(v, traj.derivative(t, 1), atol=1e-9)
        np.testing.assert_allclose(a, traj.derivative(t, 2), atol=1e-7)


def _reference(valid_plan: Plan) -> Reference:
    ref = Reference()
    ref.set_plan(valid_plan)
    return ref


def test_update_rules() -> None:
    """Duplicated, out-of-order, stale, past, non-finite and jumping updates are rejected
    and counted by reason; the accepted and the newest received revision are kept."""
    plan = joint_move_plan(Q0, Q1, 0.0, 3.0, revision=5)
    seg = plan.segments[0]
    ref = _reference(plan)
    good = update_from(seg, Q1 + 0.01, 1.0, base_revision=5, revision=6)
    ref.add_update(good, now=0.5)
    with pytest.raises(ValueError, match="duplicate"):
        ref.add_update(good, now=0.5)
    with pytest.raises(ValueError, match="stale"):
        ref.add_update(update_from(seg, Q1, 1.2, base_revision=5, revision=7), now=0.5)
    with pytest.raises(ValueError, match="past"):
        ref.add_update(update_from(seg, Q1, 0.4, base_revision=6, revision=8), now=0.5)
    jump = segment("approach", 1.5, 1.5, smooth_nodes(Q1 + 0.1, Q1, 10))
    bad = good.model_copy(update={"base_revision": 6, "revision": 9, "valid_from": 1.5,
                                  "segments": [jump]})
    with pytest.raises(ValueError, match="jump"):
        ref.add_update(bad, now=0.5)
    # a swapped pair: 11 (built on 10) arrives first, is out of order; then 10 (built on
    # the accepted 6) is accepted although a newer revision was received before
    with pytest.raises(ValueError, match="out_of_order"):
        ref.add_update(update_from(seg, Q1, 1.1, base_revision=10, revision=11), now=0.5)
    ref.add_update(update_from(good.segments[0], Q1 + 0.02, 1.1, base_revision=6,
                               revision=10), now=0.5)
    with pytest.raises(ValueError, match="stale"):  # on a base older than the accepted 10
        ref.add_update(update_from(seg, Q1, 1.2, base_revision=6, revision=13), now=0.5)
    with pytest.raises(ValueError, match="out_of_order"):  # older than the accepted 10
        ref.add_update(update_from(seg, Q1, 1.2, base_revision=3, revision=4), now=0.5)
    with pytest.raises(ValueError, match="duplicate"):
        ref.add_update(update_from(seg, Q1, 1.1, base_revision=6, revision=7), now=0.5)
    # NaN in a constructed (not decoded) message
    nan_seg = good.segments[0].model_copy(update={
        "control_points": [[float("nan")] * len(good.segments[0].control_points[0])]
        + good.segments[0].control_points[1:]})
    nan = good.model_copy(update={"base_revision": 10, "revision": 14,
                                  "segments": [nan_seg]})
    with pytest.raises(ValueError, match="non_finite"):
        ref.add_update(nan, now=0.5)
    c = ref.counters
    assert (c["rejected_duplicate"], c["rejected_stale"], c["rejected_past"], c["rejected_jump"],
            c["rejected_out_of_order"], c["rejected_non_finite"]) == (2, 2, 1, 1, 2, 1)
    assert ref.accepted_revision == 10 and ref.seen_revision == 14
    assert c["updates_accepted"] == 2


def test_update_takes_effect_only_from_valid_from_and_is_continuous() -> None:
    plan = joint_move_plan(Q0, Q1, 0.0, 3.0, revision=1)
    seg = plan.segments[0]
    ref = _reference(plan)
    untouched = _reference(plan)
    update = update_from(seg, Q1 + np.deg2rad(2.0), 1.2, base_revision=1, revision=2)
    ref.add_update(update, now=1.0)
    ts = np.arange(1.0, 3.0, 1e-3)
    prev = None
    for t in ts:
        ref.advance(t)
        p, v, a = ref.robot_reference(t)
        if t < 1.2 - 1e-9:
            np.testing.assert_array_equal(p, untouched.robot_reference(t)[0])
            assert ref.revision == 1
        if prev is not None:  # no jump: increments bounded by the rates
            assert np.abs(p - prev[0]).max() < 1e-3 * (np.abs(v).max() + np.abs(prev[1]).max()
                                                       ) + 1e-7
            assert np.abs(v - prev[1]).max() < 1e-3 * 2.0 + 1e-6
            assert np.abs(a - prev[2]).max() < 0.06
        prev = (p, v, a)
    assert ref.revision == 2
    np.testing.assert_allclose(ref.robot_reference(3.0)[0], Q1 + np.deg2rad(2.0), atol=1e-9)


def test_integral_action_removes_a_constant_disturbance(robot: Robot) -> None:
    """With a constant torque disturbance the integral (5.3) drives the error to ~0."""
    law = ComputedTorque(robot)
    q, qd = Q0.copy(), np.zeros(7)
    disturbance = np.array([5.0, -5.0, 2.0, 2.0, 1.0, 0.5, 0.2])
    dt = 1e-3
    for _ in range(3000):
        tau = law.torque(q, qd, Q0, np.zeros(7), np.zeros(7), dt)
        qdd = robot.forward_dynamics(q, qd, tau + disturbance)
        qd = qd + dt * qdd
        q = q + dt * qd
    assert np.abs(q - Q0).max() < 2e-5
    law_p = ComputedTorque(robot, k_i=np.zeros(7))
    q, qd = Q0.copy(), np.zeros(7)
    for _ in range(3000):
        tau = law_p.torque(q, qd, Q0, np.zeros(7), np.zeros(7), dt)
        qd = qd + dt * robot.forward_dynamics(q, qd, tau + disturbance)
        q = q + dt * qd
    assert np.abs(q - Q0).max() > 1e-4  # without K_I the offset remains


def test_core_holds_without_a_plan_and_never_returns_nan(robot: Robot) -> None:
    core = ControllerCore(robot)
    cmd = core.on_joint_state(0.0, Q0, np.zeros(7), np.zeros(7))
    assert cmd.holding
    np.testing.assert_allclose(cmd.tau, robot.gravity(Q0))
    core.set_plan(joint_move_plan(Q0, Q1, 0.0, 2.0))
    cmd = core.on_joint_state(0.001, Q0, np.full(7, np.nan), np.zeros(7))
    assert np.all(np.isfinite(cmd.tau)) and cmd.holding
    assert core.counters["non_finite"] == 1
    with pytest.raises(ControllerError):
        core.add_update(update_from(core_plan_seg(), Q1, 0.5, 9, 10), now=0.1)


def core_plan_seg():
    return joint_move_plan(Q0, Q1, 0.0, 2.0).segments[0]


def test_finger_setpoints_at_50_hz_with_parked_joints_zero(robot: Robot) -> None:
    core = ControllerCore(robot)
    q_h0 = np.deg2rad([90, -10, 0, 90, 60, -10, 0])
    q_h1 = np.deg2rad([90, 20, 10, 90, 60, 20, 10])
    fingers = segment("fingers", 0.0, 0.5, smooth_nodes(q_h0, q_h1, 10))
    plan = joint_move_plan(Q0, Q0, 0.0, 1.0)
    core.set_plan(plan.model_copy(update={"segments": [*plan.segments, fingers]}))
    sent = []
    for k in range(200):
        cmd = core.on_joint_state(k * 1e-3, Q0, np.zeros(7), q_h0)
        if cmd.finger_setpoint is not None:
            sent.append((k, cmd.finger_setpoint))
    assert [k for k, _ in sent] == list(range(0, 200, 20))
    for _, sp in sent:
        assert np.all(sp[[0, 3, 4]] == 0.0)
    assert any(sp[1] > 0 for _, sp in sent)  # closing finger 1


def test_tracks_an_offline_plan_in_the_sim(robot: Robot) -> None:
    """Lockstep sim + controller: joint error stays below 2 mrad along a 3 s move.

    Bound: the sim's dynamics equal the model's (tests/test_robot.py, 1e-6), so computed
    torque leaves only the 1 ms discretisation and the neglected Coriolis term
    (|C qd| <= 2 N m at these speeds against the K0 = 1200 stiffness per unit inertia).
    """
    sim = SimCore(SimConfig())
    core = ControllerCore(robot)
    try:
        sim.reset(Q0, grasp_object.random_object_pose(1))
        core.set_plan(joint_move_plan(Q0, Q1, 0.2, 3.0))
        worst = 0.0
        for _ in range(3600):
            s = sim.arm_state()
            cmd = core.on_joint_state(sim.time, s.q, s.qd, s.q_h)
            sim.command_torque(cmd.tau, sim.step_index)
            sim.step()
            worst = max(worst, float(np.abs(core.last_tracking_error).max()))
        assert worst < 2e-3
        assert np.abs(sim.arm_state().q - Q1).max() < 2e-4
        assert core.counters["torque_saturated"] == 0
    finally:
        sim.close()
