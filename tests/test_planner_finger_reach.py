"""The finger problem (4.19) on its grid (issue 16): how far a joint moves rest to rest,
why the exact (4.19c) cannot hold, and the tolerance under which it does."""

from __future__ import annotations

import numpy as np
import pytest

from models.hand import feasibility, grasp_to_joints, joints_to_grasp
from models.params import HAND, LIMITS
from services.planner.config import THESIS_Y_TOL, PlannerConfig
from services.planner.finger_reach import (
    grid_reach,
    grid_reach_closed_form,
    linear_travel_bound,
)
from services.planner.grasp import finger_reach
from services.planner.nlp import build_fingers_nlp
from services.planner.solver import NlpSolver

A_PROX = LIMITS.qdd_h_max[1]  # 400 deg/s^2 (Table A.8)
V_PROX = LIMITS.qd_h_max[1]  # 100 deg/s
T2 = 0.5

#: the printed (4.17) optimum ("max") of pose 1 of (6.3), rounded: y_G at the box
#: bound 30 mm, proximal stroke of q_h2 23.4 deg (inside the grid reach of 24.5 deg)
Q_G_POSE1 = np.array([0.0, np.deg2rad(-9.16), 0.030, 0.170])


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 8, 10, 20])
def test_grid_reach_has_the_closed_form(n: int) -> None:
    """The LP over the nodal accelerations equals a T^2/4 (1 - 2/N^2) (even N),
    a T^2/4 (1 - 1/N^2) (odd N) when the velocity bound does not bind."""
    lp = grid_reach(A_PROX, 10.0, T2, n)
    assert lp == pytest.approx(grid_reach_closed_form(A_PROX, T2, n), rel=1e-9)
    assert lp < A_PROX * T2**2 / 4.0


def test_grid_reach_of_the_printed_bounds() -> None:
    """N_G = 10, Table A.8: the proximal joints reach 24.5 deg (not the 25 deg of a
    continuous bang-bang); the distal ones are held back by the 100 deg/s bound."""
    assert np.degrees(grid_reach(A_PROX, V_PROX, T2, 10)) == pytest.approx(24.5, abs=1e-6)
    distal = grid_reach(LIMITS.qdd_h_max[2], LIMITS.qd_h_max[2], T2, 10)
    assert distal < grid_reach_closed_form(LIMITS.qdd_h_max[2], T2, 10)
    reach = finger_reach(1.0, T2, 10)
    assert reach is not None and reach[0] == pytest.approx(reach[2])
    assert reach[0] == pytest.approx(grid_reach(A_PROX, V_PROX, T2, 10))
    shrunk = finger_reach(1.0, T2, 10, acc_margin=0.06, vel_margin=0.02)
    assert shrunk is not None and np.all(shrunk < reach)
    assert finger_reach(None, T2, 10) is None


def test_linear_travel_shrinks_with_the_grid() -> None:
    """dy <= a_y T^2 / (2 N^2) for even N, nothing for odd N (v_N != 0)."""
    assert linear_travel_bound(2.0, T2, 10) == pytest.approx(2.0 * 0.25 / 200.0)
    assert linear_travel_bound(2.0, T2, 20) == pytest.approx(linear_travel_bound(2.0, T2, 10) / 4)
    assert linear_travel_bound(2.0, T2, 3) == 0.0


def _solve_fingers(y_tol: float) -> tuple[bool, np.ndarray, np.ndarray]:
    q0 = np.asarray(HAND.q_h0)
    q_end = grasp_to_joints(Q_G_POSE1)
    assert np.all(feasibility(q_end, Q_G_POSE1) <= 1e-9)
    nlp = build_fingers_nlp(10, T2, y_tol, PlannerConfig.thesis())
    lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
    X = nlp.layout["X"]
    for idx, val in ((X[:7, 0], q0), (X[:7, -1], q_end), (X[7:, 0], 0.0), (X[7:, -1], 0.0)):
        lbx[idx] = val
        ubx[idx] = val
    n = X.shape[1]
    s = np.linspace(0.0, 1.0, n)
    q = q0[:, None] + (q_end - q0)[:, None] * (3 * s**2 - 2 * s**3)
    w0 = np.zeros(nlp.n_w)
    w0[X.ravel()] = np.vstack([q, np.zeros_like(q)]).ravel()
    p = np.array([joints_to_grasp(q0)[2], joints_to_grasp(q_end)[2]])
    res = NlpSolver(nlp).solve(p, w0, lbx, ubx)
    return res.success, nlp.block(res.w, "X"), nlp.block(res.w, "U")


def test_exact_linear_y_G_is_infeasible_at_the_printed_bounds() -> None:
    """(4.19) as printed: rest to rest (4.19d), the bound (4.19f), y_G exactly on the
    line (4.19c) over 30 mm: no solution, although the strokes are inside the reach."""
    stroke = np.abs(grasp_to_joints(Q_G_POSE1) - np.asarray(HAND.q_h0))[[1, 5]]
    assert np.all(stroke < grid_reach(A_PROX, V_PROX, T2, 10))
    ok, _, _ = _solve_fingers(0.0)
    assert not ok


def test_thesis_tolerance_solves_with_y_G_near_the_line() -> None:
    """With (4.19c) to within THESIS_Y_TOL the same problem solves: every interior node
    within the tolerance of the line, the bounds held, and a proximal joint at its
    acceleration bound (the thesis' Sec. 6.2: the fingers close nearly as fast as the
    bounds allow)."""
    ok, X, U = _solve_fingers(THESIS_Y_TOL)
    assert ok
    y = np.array([joints_to_grasp(X[:7, k])[2] for k in range(X.shape[1])])
    line = np.linspace(y[0], y[-1], len(y))
    assert np.max(np.abs(y - line)) <= THESIS_Y_TOL + 1e-7
    assert np.max(np.abs(y - line)) > 1e-4  # not on the line: it cannot be
    a = np.asarray(LIMITS.qdd_h_max)[:, None]
    assert np.all(np.abs(U) <= a + 1e-6)
    assert np.max(np.abs(U[[1, 5]]) / a[[1, 5]]) > 0.99
