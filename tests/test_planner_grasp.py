"""The grasp problems of Sec. 4.1: (4.7), (4.13), (4.17)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models.grasp_object import PHI_G_RANGE, random_object_pose, rotation_object_to_grasp
from models.hand import feasibility, grasp_to_joints
from models.params import LIMITS, SCENARIO
from models.robot import Robot
from services.planner.grasp import (
    GraspStateProblem,
    choose_grasp,
    finger_reach,
    grasp_angles_by_preference,
    grasp_candidates,
    optimal_grasp_angle,
    s_zgh,
    transform_hand_to_camera,
)
from services.planner.ik import solve_hand_ik

SEEDS = (0, 1, 2, 3, 4)


@pytest.fixture(scope="module")
def grasp_state() -> GraspStateProblem:
    return GraspStateProblem(reach=finger_reach(0.8, SCENARIO.t2))


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.mark.parametrize("seed", range(20))
def test_grasp_angle_is_the_global_optimum(seed: int) -> None:
    """(4.7): the closed form beats a dense grid of phi_g over [0, 110 deg]."""
    R = random_object_pose(seed)[:3, :3]
    phi, s = optimal_grasp_angle(R)
    assert PHI_G_RANGE[0] <= phi <= PHI_G_RANGE[1]
    grid = np.linspace(*PHI_G_RANGE, 20001)
    # R_o^g(phi) of (4.4) for the whole grid at once (checked against the model at a few)
    R_og = (Rotation.from_euler("z", -np.pi) * Rotation.from_euler("x", -np.pi / 2)
            * Rotation.from_euler("y", grid[:, None])).as_matrix()
    for i in (0, 7777, 20000):
        np.testing.assert_allclose(R_og[i], rotation_object_to_grasp(grid[i]), atol=1e-12)
    s_grid = (R @ R_og)[:, 2, 2]
    assert s**2 >= np.max(s_grid**2) - 1e-9
    assert s == pytest.approx((R @ rotation_object_to_grasp(phi))[2, 2])


def test_grasp_frame_choice_keeps_the_camera_clear(robot: Robot) -> None:
    """(4.13): the printed reading (||d_0^c|| larger) picks g, whose hand pose is reachable
    from (6.1a) and keeps the camera outboard, above the object; g~ needs joint 7 past
    its limit for most poses. The 'height' reading is a near tie (hand vertical)."""
    H_hc = transform_hand_to_camera(robot)
    q0 = np.asarray(SCENARIO.q0_a)
    reachable = {False: 0, True: 0}
    for seed in SEEDS:
        H = random_object_pose(seed)
        phi, _ = optimal_grasp_angle(H[:3, :3])
        cands = grasp_candidates(H, phi, H_hc)
        best = choose_grasp(cands, "norm")[0]
        assert not best.flipped
        cam_height = best.transform_camera_to_base[2, 3] - best.grasp_point_base[2]
        assert cam_height > 0.02  # camera above the grasp point
        heights = [c.transform_camera_to_base[2, 3] for c in cands]
        assert abs(heights[0] - heights[1]) < 0.03  # 'height' reading: near tie
        for c in cands:
            try:
                solve_hand_ik(robot, c.transform_hand_to_base, q0, q0, extra_seeds=1)
                reachable[c.flipped] += 1
            except Exception:
                pass
    assert reachable[False] >= len(SEEDS) - 1
    assert reachable[True] < reachable[False]


@pytest.mark.parametrize("variant", ["max", "min"])
@pytest.mark.parametrize("seed", SEEDS)
def test_final_grasp_state_meets_its_constraints(grasp_state: GraspStateProblem, robot: Robot,
                                                 seed: int, variant: str) -> None:
    """(4.17), both signs: solved, d_G = 0, s_zGh >= 0, h_G <= 0, inside the q_G box."""
    H = random_object_pose(seed)
    phi, _ = optimal_grasp_angle(H[:3, :3])
    cand = grasp_candidates(H, phi, transform_hand_to_camera(robot))[0]
    R = cand.transform_hand_to_base[:3, :3]
    res = grasp_state.solve(R, variant)
    assert res.success, res.reason
    q_G = res.q_G
    assert q_G[0] == 0.0
    assert np.all(q_G >= np.asarray(LIMITS.q_g_min) - 1e-7)
    assert np.all(q_G <= np.asarray(LIMITS.q_g_max) + 1e-7)
    assert s_zgh(R, q_G) >= -1e-7
    assert np.all(feasibility(grasp_to_joints(q_G), q_G) <= 1e-7)


def test_the_two_signs_order_the_height(grasp_state: GraspStateProblem, robot: Robot) -> None:
    """(4.17a): the '-' sign (max) gives a larger s_zGh than the '+' sign (min)."""
    H = random_object_pose(0)
    phi, _ = optimal_grasp_angle(H[:3, :3])
    R = grasp_candidates(H, phi, transform_hand_to_camera(robot))[0].transform_hand_to_base[:3, :3]
    assert grasp_state.solve(R, "max").s_zgh > grasp_state.solve(R, "min").s_zgh


@pytest.mark.parametrize("seed", range(10))
def test_grasp_angles_by_preference_follow_s_zg(seed: int) -> None:
    """(4.7) order: the optimum first, then the grid by non-increasing s_zg^2, all in
    [0, 110 deg], every grid angle once."""
    R = random_object_pose(seed)[:3, :3]
    phis = grasp_angles_by_preference(R, np.deg2rad(1.0))
    assert phis[0] == optimal_grasp_angle(R)[0]
    assert len(phis) >= 111 and len(set(np.round(phis, 12))) == len(phis)
    assert all(PHI_G_RANGE[0] <= p <= PHI_G_RANGE[1] for p in phis)
    s2 = [(R @ rotation_object_to_grasp(p))[2, 2] ** 2 for p in phis]
    assert all(a >= b - 1e-12 for a, b in zip(s2, s2[1:], strict=False))
