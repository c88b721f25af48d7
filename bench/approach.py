"""Approach motions without a planner, for the vision benchmark and tests.

An approach starts at a start state (6.1a) or (6.1b) and ends with the camera
``height`` [m] above the object's grasp point d_0^g (4.9), looking straight down
(z_c = -z_0) with x_c the start camera's x axis laid horizontal. The goal
configuration comes from damped-least-squares inverse kinematics on the pinocchio model
(``models.robot.Robot``, geometric Jacobian (2.6)-(2.8) of the 'camera' frame); the
motion is the straight line between start and goal in joint space.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from models import grasp_object
from models.params import LIMITS
from models.robot import Robot

__all__ = ["ApproachError", "approach_configurations", "camera_goal", "solve_ik"]


class ApproachError(Exception):
    """The inverse kinematics of an approach goal did not converge."""


def camera_goal(transform_object_to_base: np.ndarray, transform_camera_to_base_start: np.ndarray,
                height: float = 0.25) -> np.ndarray:
    """H_0^c of the approach goal: ``height`` [m] above d_0^g, looking down."""
    p_grasp = (transform_object_to_base[:3, :3] @ grasp_object.GRASP_POINT_OBJECT
               + transform_object_to_base[:3, 3])
    z_c = np.array([0.0, 0.0, -1.0])
    x_c = transform_camera_to_base_start[:3, 0].copy()
    x_c[2] = 0.0
    if np.linalg.norm(x_c) < 1e-6:
        x_c = np.array([0.0, -1.0, 0.0])
    x_c /= np.linalg.norm(x_c)
    H = np.eye(4)
    H[:3, :3] = np.column_stack((x_c, np.cross(z_c, x_c), z_c))
    H[:3, 3] = p_grasp + np.array([0.0, 0.0, height])
    return H


def solve_ik(robot: Robot, transform_target_to_base: np.ndarray, q_init: np.ndarray,
             frame: str = "camera", *, damping: float = 0.05, max_iter: int = 300,
             tol_position: float = 1e-4, tol_angle: float = 1e-3) -> np.ndarray:
    """q [rad] with fk(q, frame) = target, by damped least squares from ``q_init``.

    Each step dq = J^T (J J^T + damping^2 I)^-1 [e_p; e_R] with the position error e_p
    [m] and the rotation-vector error e_R [rad] in the base frame, clipped to the joint
    limits of Table A.8 (95 %). Raises :class:`ApproachError` if it does not converge.
    """
    q_max = 0.95 * np.asarray(LIMITS.q_max)
    q = np.clip(np.asarray(q_init, dtype=float).copy(), -q_max, q_max)
    R_t, p_t = transform_target_to_base[:3, :3], transform_target_to_base[:3, 3]
    for _ in range(max_iter):
        H = robot.fk(q, frame)
        e_p = p_t - H[:3, 3]
        e_r = Rotation.from_matrix(R_t @ H[:3, :3].T).as_rotvec()
        if np.linalg.norm(e_p) < tol_position and np.linalg.norm(e_r) < tol_angle:
            return q
        e = np.concatenate((e_p, e_r))
        J = robot.jacobian(q, frame)
        dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
        step = np.linalg.norm(dq)
        if step > 0.2:
            dq *= 0.2 / step
        q = np.clip(q + dq, -q_max, q_max)
    raise ApproachError(
        f"IK for {frame!r} did not converge: |e_p| = {np.linalg.norm(e_p):.2e} m, "
        f"|e_R| = {np.linalg.norm(e_r):.2e} rad"
    )


def approach_configurations(robot: Robot, q0: np.ndarray, transform_object_to_base: np.ndarray,
                            n: int, height: float = 0.25) -> np.ndarray:
    """(n, 7) joint configurations evenly spaced from ``q0`` to the approach goal."""
    q0 = np.asarray(q0, dtype=float)
    goal = camera_goal(transform_object_to_base, robot.fk(q0, "camera"), height)
    q_goal = solve_ik(robot, goal, q0)
    s = np.linspace(0.0, 1.0, n)[:, None]
    return q0 + s * (q_goal - q0)
