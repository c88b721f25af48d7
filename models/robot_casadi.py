"""The same arm model as CasADi expressions, for the planner (Sec. 2.2).

Built directly from ``models.robot_description`` (not from the URDF file and not with
pinocchio: the PyPI ``pin`` wheel has no ``pinocchio.casadi``), so that it is an
independent implementation that the tests compare against pinocchio:

- forward kinematics by chaining the homogeneous transforms of Table A.1 (2.2)-(2.5);
- geometric Jacobians (2.6)-(2.8): J_v by symbolic differentiation of the origin,
  J_w column j = the world axis of joint j for bodies downstream of it;
- mass matrix D(q) = sum_i m_i J_v,i' J_v,i + J_w,i' R_i I_i R_i' J_w,i (2.12);
- gravity g(q) = -sum_i m_i J_v,i' g_0 with g_0 along -z of frame 0 (2.9).

Finger joints are locked at ``q_h`` as in ``models.robot.Robot``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from models.params import GRAVITY, HAND
from models.robot import FRAMES, N_JOINTS
from models.robot_description import (
    ARM_JOINTS,
    FINGER_JOINTS,
    RobotDescription,
    build_description,
)


def rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll), elementary rotations (2.1a)-(2.1c)."""
    r, p, y = rpy
    cx, sx, cy, sy, cz, sz = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def axis_rotation(axis: np.ndarray, angle: ca.SX | float) -> ca.SX:
    """Rotation by ``angle`` about the unit ``axis`` (Rodrigues)."""
    k = ca.SX(np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]],
                        [-axis[1], axis[0], 0]]))
    return ca.SX.eye(3) + ca.sin(angle) * k + (1 - ca.cos(angle)) * (k @ k)


def homogeneous(R: ca.SX, d: ca.SX) -> ca.SX:
    """H = [R d; 0 1] (2.2)."""
    return ca.vertcat(ca.horzcat(R, d), ca.horzcat(ca.SX.zeros(1, 3), ca.SX.ones(1, 1)))


class CasadiRobot:
    """Symbolic FK, Jacobians, D(q) and g(q) of the 7-DoF arm as ``casadi.Function``s.

    Attributes:
        q: the SX symbol of the joint angles (7) [rad].
        fk: dict frame -> Function(q) -> 4x4 H_0^frame.
        jacobian: dict frame -> Function(q) -> 6x7 [J_v; J_w] in the base frame.
        mass_matrix: Function(q) -> 7x7 D(q).
        gravity: Function(q) -> 7 g(q).
    """

    def __init__(
        self,
        q_h: np.ndarray | list[float] | None = None,
        description: RobotDescription | None = None,
    ) -> None:
        desc = description or build_description()
        q_h_lock = np.asarray(HAND.q_h0 if q_h is None else q_h, dtype=float)
        finger_values = {name: float(q_h_lock[k]) for name, k in FINGER_JOINTS}
        self.q = ca.SX.sym("q", N_JOINTS)
        q = self.q

        transforms: dict[str, ca.SX] = {desc.links[0].name: ca.SX.eye(4)}
        # world axis of each arm joint and the set of arm joints above each link
        joint_axes: dict[int, ca.SX] = {}
        ancestors: dict[str, set[int]] = {desc.links[0].name: set()}
        for joint in desc.joints:
            parent_T = transforms[joint.parent]
            origin = homogeneous(ca.SX(rpy_matrix(joint.rpy)), ca.SX(np.array(joint.xyz)))
            T = parent_T @ origin
            above = set(ancestors[joint.parent])
            if joint.kind == "revolute":
                axis = np.asarray(joint.axis, dtype=float)
                if joint.name in ARM_JOINTS:
                    idx = ARM_JOINTS.index(joint.name)
                    angle = q[idx]
                    joint_axes[idx] = T[:3, :3] @ ca.SX(axis)
                    above.add(idx)
                else:
                    angle = finger_values[joint.name]
                T = T @ homogeneous(axis_rotation(axis, angle), ca.SX.zeros(3, 1))
            transforms[joint.child] = T
            ancestors[joint.child] = above

        def jac(T: ca.SX, point: ca.SX, link: str) -> ca.SX:
            jv = ca.jacobian(point, q)
            cols = [joint_axes[j] if j in ancestors[link] else ca.SX.zeros(3, 1)
                    for j in range(N_JOINTS)]
            return ca.vertcat(jv, ca.horzcat(*cols))

        D = ca.SX.zeros(N_JOINTS, N_JOINTS)
        g_vec = ca.SX(np.asarray(GRAVITY, dtype=float))
        g = ca.SX.zeros(N_JOINTS, 1)
        for link in desc.links:
            if link.body is None:
                continue
            T = transforms[link.name]
            R = T[:3, :3]
            p_com = T[:3, 3] + R @ ca.SX(np.asarray(link.body.com, dtype=float))
            J = jac(T, p_com, link.name)
            jv, jw = J[:3, :], J[3:, :]
            inertia = ca.SX(np.diag(link.body.inertia))
            D += link.body.mass * (jv.T @ jv) + jw.T @ (R @ inertia @ R.T) @ jw
            g -= link.body.mass * (jv.T @ g_vec)

        self.fk: dict[str, ca.Function] = {}
        self.jacobian: dict[str, ca.Function] = {}
        for public, link_name in FRAMES.items():
            T = transforms[link_name]
            self.fk[public] = ca.Function(f"fk_{public}", [q], [T], ["q"], ["H"])
            self.jacobian[public] = ca.Function(
                f"jacobian_{public}", [q], [jac(T, T[:3, 3], link_name)], ["q"], ["J"]
            )
        self.mass_matrix = ca.Function("mass_matrix", [q], [D], ["q"], ["D"])
        self.gravity = ca.Function("gravity", [q], [g], ["q"], ["g"])
