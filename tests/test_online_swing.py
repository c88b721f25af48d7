"""Updates of segment 2 while it runs, for a moving object (issue 17,
``services.planner.online.swing``): the swing goes on from the current reference
without a jump (the controller's own check), its end reaches the moved and carried hand
pose moving at the new velocity (forward kinematics, independent of the QP), the
retreat starts where it ends, and the schedule opens and closes when it should."""

from __future__ import annotations

import numpy as np
import pytest

from models.grasp_object import random_object_pose
from services.controller.reference import Reference
from services.planner.config import PlannerConfig
from services.planner.messages import outcome_to_plan
from services.planner.online import OnlineUpdater
from services.planner.online.swing import (
    MIN_SWING_HORIZON_S,
    swing_open,
    swing_over,
    swing_update_for,
    update_swing,
)
from services.planner.planner import OfflinePlanner

VELOCITY = np.array([0.03, -0.02, 0.0])  # [m/s]
T_START = 2.0  # [s]
DP = np.array([0.004, 0.002, 0.0])  # [m] the grasp-time pose moved
DV = np.array([0.0, 0.01, 0.0])  # [m/s] and its velocity changed


@pytest.fixture(scope="module")
def setup():
    planner = OfflinePlanner(PlannerConfig.moving())
    out = planner.plan(random_object_pose(1), object_velocity=VELOCITY)
    assert out.success, out.reason
    plan = outcome_to_plan(out, "t", 1, T_START)
    return out, plan


def _updater(out, plan) -> OnlineUpdater:
    up = OnlineUpdater()
    up.reset(plan, out.object_pose, VELOCITY)
    return up


@pytest.mark.parametrize("scale", [1.0, 3.0])  # 4.5 mm and 10 mm/s; 13 mm and 30 mm/s
def test_the_swing_is_updated_while_it_runs_without_a_jump(setup, scale: float) -> None:
    """Also a correction of centimetres: ramped in (the whole of it at the first node
    after valid-from was primal infeasible in the stack)."""
    out, plan = setup
    dp, dv = scale * DP, scale * DV
    up = _updater(out, plan)
    g_old, r_old = up.segments["grasp"], up.segments["retreat"]
    t_act = g_old.t_start + 0.05  # the fingers are closing
    assert swing_open(up, t_act) and not swing_over(up, t_act)
    H = out.object_pose.copy()
    H[:3, 3] += dp
    res = update_swing(up, H, t_act, VELOCITY + dv)
    assert res.ok, res.reason
    assert res.kind == "swing" and res.changed == ("grasp", "retreat")
    vf = t_act + up.config.dt_prime
    g_new, r_new = res.segments["grasp"], res.segments["retreat"]
    assert g_new.t_start == pytest.approx(vf) and g_new.t_end == pytest.approx(g_old.t_end)
    # the controller takes it: no jump at valid-from (its own tolerances)
    ref = Reference()
    ref.set_plan(plan)
    ref.add_update(up.message(res, plan.revision, 2), now=t_act)
    assert ref.counters["updates_accepted"] == 1
    # its end: the hand pose moved by DP and carried by DV over T2, moving with DV more
    robot = up.robot
    q_old, qd_old, _ = (x[:, 0] for x in g_old.sample(np.array([g_old.t_end])))
    q_new, qd_new, _ = (x[:, 0] for x in g_new.sample(np.array([g_new.t_end])))
    shift = robot.fk(q_new, "hand")[:3, 3] - robot.fk(q_old, "hand")[:3, 3]
    np.testing.assert_allclose(shift, dp + dv * g_old.duration, atol=1.5e-3 * scale)
    dv_hand = (robot.jacobian(q_new, "hand")[:3] @ qd_new
               - robot.jacobian(q_old, "hand")[:3] @ qd_old)
    np.testing.assert_allclose(dv_hand, dv, atol=2e-3 * scale)
    # the retreat starts where the new swing ends, at the same time as planned
    assert r_new.t_start == pytest.approx(r_old.t_start)
    for a, b in zip(g_new.evaluate(g_new.t_end), r_new.evaluate(r_new.t_start), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    # adopted: both poses are the new aim, nothing pending
    up.commit(res)
    np.testing.assert_allclose(up.pose_grasp, H)
    np.testing.assert_allclose(up.velocity_grasp, VELOCITY + dv)
    assert not up.grasp_pending


def test_the_swing_schedule_opens_after_its_start_and_closes_before_its_end(setup) -> None:
    out, plan = setup
    up = _updater(out, plan)
    g = up.segments["grasp"]
    dt = up.config.dt_prime
    assert not swing_open(up, g.t_start - dt - 0.01)  # the update before it does this
    assert not swing_over(up, g.t_start - dt - 0.01)  # (and the loop waits for it)
    late = g.t_end - MIN_SWING_HORIZON_S - dt + 0.01
    assert swing_over(up, late) and not swing_open(up, late)
    t_act = g.t_start + 0.05
    assert swing_update_for(up, out.object_pose, None, t_act, (2e-4, 1e-3)) is None  # still
    assert swing_update_for(up, out.object_pose, VELOCITY, t_act, (2e-4, 1e-3)) is None
    moved = swing_update_for(up, out.object_pose, VELOCITY + DV, t_act, (2e-4, 1e-3))
    assert moved is not None and moved.ok, moved and moved.reason
    # a segment-1 update not yet answered by segments 2, 3: no swing update on top
    a = up.update_approach(out.object_pose, T_START + 0.5, velocity=VELOCITY + DV)
    assert a.ok, a.reason
    up.commit(a)
    assert up.grasp_pending and not swing_open(up, up.segments["grasp"].t_start + 0.05)


def test_the_loop_updates_the_swing_only_when_asked(setup) -> None:
    """OnlineConfig.swing_updates (planner --swing-updates) gates the schedule's segment-2
    branch: off (the default, the thesis' schedule), the loop ends once segments 2, 3
    are done; on, a changed aim during the swing is published as an update."""
    from dataclasses import replace

    from common.bus import MemoryNetwork
    from services.planner.moving import MovingTarget
    from services.planner.online_node import OnlineUpdateLoop

    out, plan = setup
    for on in (False, True):
        loop = OnlineUpdateLoop(MemoryNetwork().bus("planner"), iter(range(2, 99)).__next__,
                                moving=True)
        published: list = []
        loop._publish = lambda res, t, approach=None, sink=published: sink.append(res)
        try:
            loop.updater.config = replace(loop.updater.config, swing_updates=on)
            loop.start(plan, out.object_pose, velocity=VELOCITY)
            g = loop.updater.segments["grasp"]
            H = out.object_pose.copy()
            H[:3, 3] += DP
            with loop._cv:
                loop._step(g.t_start + 0.05, MovingTarget(H, VELOCITY + DV, np.zeros(3),
                                                          g.t_start))
                active = loop._active
            if on:
                assert [r.kind for r in published] == ["swing"] and active
            else:
                assert not published and not active
        finally:
            loop.close()
