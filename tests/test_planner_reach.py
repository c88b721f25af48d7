"""(4.7)-(4.13) among the reachable grasps (issue 12 part 2): where the printed optimum
of (4.7) has no IK solution (its hand pose (4.10) or a swing pose (4.24) is beyond the
reach), the planner takes the best reachable grasp angle in one pass."""

from __future__ import annotations

import numpy as np
import pytest

from models import ik as closed_form
from models.grasp_object import random_object_pose
from models.params import SCENARIO
from services.planner.config import PlannerConfig
from services.planner.grasp import choose_grasp, grasp_candidates, optimal_grasp_angle
from services.planner.planner import OfflinePlanner

#: poses of (6.3) whose printed (4.7) grasp is out of reach: seed 10 the grasp pose
#: itself, seed 9 a swing pose (bench/results/offline_planning_a_thesis_robot_cfik.json)
GRASP_OUT, SWING_OUT = 10, 9


@pytest.fixture
def planner(offline_planner: OfflinePlanner) -> OfflinePlanner:
    """The session's default planner (tests/conftest.py)."""
    return offline_planner


@pytest.mark.parametrize("seed", [GRASP_OUT, SWING_OUT])
def test_one_pass_takes_the_best_reachable_grasp(planner: OfflinePlanner, seed: int) -> None:
    H = random_object_pose(seed)
    phi_opt, _ = optimal_grasp_angle(H[:3, :3])
    printed = choose_grasp(grasp_candidates(H, phi_opt, planner.hand_to_camera), "norm")[0]
    if seed == GRASP_OUT:
        with pytest.raises(closed_form.Unreachable):
            closed_form.solve(printed.transform_hand_to_base, "hand", SCENARIO.q0_a)
    out = planner.plan(H, one_pass=True)
    assert out.success, out.reason
    assert out.attempts == 1 and out.unreachable_grasps >= 1
    assert out.phi_g != pytest.approx(phi_opt)
    # the chosen grasp keeps the configured distance from full stretch (4.10)
    cand = next(c for c in grasp_candidates(H, out.phi_g, planner.hand_to_camera)
                if c.flipped == out.flipped)
    d = closed_form.wrist_distance(cand.transform_hand_to_base)
    assert d <= closed_form.R_OUT - planner.config.reach_stretch_m + 1e-12


def test_thesis_pipeline_fails_there(planner_with) -> None:
    """The printed pipeline (one attempt at the (4.7) optimum) on the same pose: a typed
    failure of (4.30), the grasp pose out of reach (exact, closed-form IK)."""
    thesis = planner_with(grasp_fallback=False, reach_select=False)
    assert thesis.config == PlannerConfig(grasp_fallback=False, reach_select=False)
    out = thesis.plan(random_object_pose(GRASP_OUT))
    assert not out.success and out.failed_problem == "4.30"
    assert "out of reach" in out.reason
    assert np.isnan(out.phi_g)
