"""The thesis' formulations stay selectable and behave as reported."""

from __future__ import annotations

import pytest

from models.grasp_object import random_object_pose
from services.planner.config import PlannerConfig
from services.planner.planner import OfflinePlanner


@pytest.fixture(scope="module")
def thesis_planner() -> OfflinePlanner:
    return OfflinePlanner(PlannerConfig.thesis())


def test_thesis_fingers_as_printed_are_infeasible_here(thesis_planner: OfflinePlanner) -> None:
    """(4.17) + (4.19c) exactly as printed: the closed-finger optimum sits at a corner of
    the q_G box that the proximal joints cannot reach in T2 = 0.5 s with y_G exactly
    linear; the planner reports it as a typed failure of (4.19), not an exception."""
    out = thesis_planner.plan(random_object_pose(0))
    assert not out.success
    assert out.failed_problem == "4.19"
    assert out.records["4.17"].success
    assert "Infeasible" in out.records["4.19"].status


def test_thesis_robot_variant_keeps_the_printed_costs(thesis_planner: OfflinePlanner) -> None:
    """The printed effort sum starts at k = 1 (u_0 free) and the junction accelerations
    are not pinned in the thesis variants."""
    cfg = PlannerConfig.thesis_robot()
    assert not cfg.effort_from_zero and not cfg.match_junction_acceleration
    assert not cfg.grasp_fallback and not cfg.funnel_midpoints
    assert thesis_planner.config.finger_y_tol == 0.0
    assert thesis_planner.config.finger_reach_fraction is None
