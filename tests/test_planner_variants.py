"""The thesis' formulations stay selectable and behave as reported."""

from __future__ import annotations

import numpy as np
import pytest

from models.grasp_object import random_object_pose
from models.params import HAND
from services.planner.config import THESIS_Y_TOL, PlannerConfig
from services.planner.planner import OfflinePlanner


@pytest.fixture(scope="module")
def thesis_planner() -> OfflinePlanner:
    return OfflinePlanner(PlannerConfig.thesis())


def test_thesis_fingers_solve_within_the_grid_reach(thesis_planner: OfflinePlanner) -> None:
    """The printed formulation in its feasible reading (docs/models.md): (4.17) ends
    within the stroke of the (4.19) grid, (4.19c) within THESIS_Y_TOL; both solve on
    pose 0, whose unbounded (4.17) optimum needs a 24.8 deg proximal stroke (> 24.5)."""
    out = thesis_planner.plan(random_object_pose(0), verify=False)
    assert out.records["4.17"].success and out.records["4.19"].success
    reach = thesis_planner.grasp_state.solvers["max"].nlp.ubx[4:] - np.asarray(HAND.q_h0)[
        [1, 2, 5, 6]]
    assert np.degrees(reach[[0, 2]]) == pytest.approx([24.5, 24.5], abs=1e-6)
    stroke = np.abs(out.nodes["fingers"]["q"][:, -1] - np.asarray(HAND.q_h0))[[1, 2, 5, 6]]
    assert np.all(stroke <= reach + 1e-9)


def test_literal_thesis_has_no_finger_tolerance_and_no_reach() -> None:
    """``thesis_literal``: every symbol as printed (tests/test_planner_finger_reach.py
    shows that its (4.19) has no solution)."""
    cfg = PlannerConfig.thesis_literal()
    assert cfg.finger_y_tol == 0.0 and cfg.finger_reach_fraction is None
    assert cfg.margin_finger_acc == 0.0 and cfg.margin_qd == 0.0
    assert PlannerConfig.thesis().finger_y_tol == THESIS_Y_TOL


def test_thesis_variants_keep_the_printed_costs(thesis_planner: OfflinePlanner) -> None:
    """The printed effort sum starts at k = 1 (u_0 free) and the junction accelerations
    are not pinned in the thesis variants; the printed variant has no bound margins."""
    for cfg in (PlannerConfig.thesis_robot(), thesis_planner.config):
        assert not cfg.effort_from_zero and not cfg.match_junction_acceleration
        assert not cfg.grasp_fallback and not cfg.funnel_midpoints
    cfg = thesis_planner.config
    assert (cfg.margin_q, cfg.margin_qd, cfg.margin_tau, cfg.margin_finger_acc) == (0, 0, 0, 0)
