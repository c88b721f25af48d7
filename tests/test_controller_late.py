"""A late tick (issue 15, item 2): the sim applies the newest torque it has, as a robot
interface does, so a torque that misses its step is replaced by the previous step's.
The controller must stay stable through that: through one late tick in ten, and through
a torque that is always one tick late (computed from the state of step k, applied at
step k + 1), along the 3 s move of tests/test_controller.py. A long dead time is not
tolerated, and the test tells: at a constant 25 ms the same loop loses its stability.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from models import grasp_object
from models.params import SCENARIO, TAU_RATED
from models.robot import Robot
from services.controller.core import ControllerCore
from services.sim.core import SimConfig, SimCore
from tests.controller_plans import joint_move_plan

Q0 = np.asarray(SCENARIO.q0_a)
Q1 = Q0 + np.deg2rad([20.0, 15.0, -10.0, 20.0, 15.0, -20.0, 30.0])


def _track(late=lambda k: False, delay: int = 0) -> tuple[float, float]:
    """(worst joint tracking error [rad], final error to Q1 [rad]) of the move when
    step k's torque is ``delay`` steps old, and when ``late(k)`` the previous step's
    torque is applied again (the one for step k missed it)."""
    sim, core = SimCore(SimConfig()), ControllerCore(Robot())
    try:
        sim.reset(Q0, grasp_object.random_object_pose(1))
        core.set_plan(joint_move_plan(Q0, Q1, 0.2, 3.0))
        worst, queue = 0.0, deque()
        applied = None
        for k in range(3600):
            s = sim.arm_state()
            queue.append(core.on_joint_state(sim.time, s.q, s.qd, s.q_h).tau)
            due = queue[0] if len(queue) > delay else queue[-1]
            if len(queue) > delay:
                queue.popleft()
            if applied is None or not late(k):
                applied = due
            sim.command_torque(np.clip(applied, -TAU_RATED, TAU_RATED))
            sim.step()
            worst = max(worst, float(np.abs(core.last_tracking_error).max()))
            if not np.isfinite(worst) or worst > 1.0:
                return float("inf"), float("inf")
        return worst, float(np.abs(sim.arm_state().q - Q1).max())
    finally:
        sim.close()


@pytest.fixture(scope="module")
def nominal() -> float:
    worst, final = _track()
    assert final < 1e-3
    return worst


@pytest.mark.parametrize("late, delay", [(lambda k: k % 10 == 5, 0), (lambda k: False, 1)],
                         ids=["one tick in ten late", "every tick one late"])
def test_the_controller_is_stable_through_late_ticks(nominal: float, late, delay) -> None:
    worst, final = _track(late, delay)
    assert worst < 1.5 * nominal  # [rad] the tracking error hardly changes
    assert final < 1e-3  # [rad] and the move ends where it should


def test_a_long_dead_time_is_not_tolerated(nominal: float) -> None:
    """The check above can fail: a constant 25 ms dead time makes the loop unstable."""
    worst, _ = _track(delay=25)
    assert worst > 100 * nominal
