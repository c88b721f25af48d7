"""Cheap symbolic dynamics for the planner NLPs: D(q) u + g(q) and the full RNEA torque.

``models.robot_casadi.CasadiRobot.mass_matrix`` forms D(q) (2.12) explicitly, an SX
graph of ~15,600 nodes; inlined at every collocation node it dominates build and solve
time. The torque constraints (4.31), (4.33) only need the product D(q) u, which follows
from the kinetic energy T(q, qd) = sum_i 1/2 m_i |J_v,i qd|^2 + 1/2 w_i' R_i I_i R_i' w_i
(2.10)-(2.12); neither needs D itself:

- D(q) u + g(q): Newton-Euler at qd = 0 (no velocity terms): body accelerations
  forward along the tree, the joint torques tau_j = z_j . sum (n_i + (c_i - p_j) x f_i)
  over the bodies below joint j; ~3,500 SX nodes instead of ~17,600 for D and g;
- C(q, qd) qd = d/dq [grad_qd T] . qd - grad_q T (Euler-Lagrange (2.9), (2.13)) by AD
  of the kinetic energy, for the exact variant (4.31) and for checks.

The kinematic tree is rebuilt here from ``models.robot_description`` (the same data
that feeds ``CasadiRobot`` and the URDF), with the finger joints locked at q_h,0.
``tests/test_planner_dynamics.py`` checks both functions against pinocchio's RNEA.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from models.params import GRAVITY, HAND
from models.robot import N_JOINTS
from models.robot_casadi import axis_rotation, rpy_matrix
from models.robot_description import ARM_JOINTS, FINGER_JOINTS, build_description

__all__ = ["TorqueModel"]


class TorqueModel:
    """SX functions of the arm torques, cheap enough to inline at every node.

    Attributes:
        static: Function(q, u) -> D(q) u + g(q) [N m], the expression of (4.33).
        full: Function(q, qd, u) -> D(q) u + C(q, qd) qd + g(q) [N m] (4.31).
        coriolis: Function(q, qd) -> C(q, qd) qd [N m].
    """

    def __init__(self, q_h: np.ndarray | list[float] | None = None) -> None:
        desc = build_description()
        q_h_lock = np.asarray(HAND.q_h0 if q_h is None else q_h, dtype=float)
        fingers = {name: float(q_h_lock[k]) for name, k in FINGER_JOINTS}
        q = ca.SX.sym("q", N_JOINTS)
        qd = ca.SX.sym("qd", N_JOINTS)
        u = ca.SX.sym("u", N_JOINTS)
        root = desc.links[0].name
        zero = ca.SX.zeros(3, 1)
        rot: dict[str, ca.SX] = {root: ca.SX.eye(3)}
        pos: dict[str, ca.SX] = {root: zero}
        omega: dict[str, ca.SX] = {root: zero}  # angular velocity (for T)
        alpha: dict[str, ca.SX] = {root: zero}  # angular acceleration at qd = 0
        acc: dict[str, ca.SX] = {root: zero}  # acceleration of the frame origin at qd = 0
        above: dict[str, list[int]] = {root: []}
        axis_world: dict[int, ca.SX] = {}
        joint_origin: dict[int, ca.SX] = {}
        for joint in desc.joints:
            R = rot[joint.parent] @ ca.SX(rpy_matrix(joint.rpy))
            p = pos[joint.parent] + rot[joint.parent] @ ca.SX(np.array(joint.xyz))
            w, al = omega[joint.parent], alpha[joint.parent]
            a = acc[joint.parent] + ca.cross(al, p - pos[joint.parent])
            anc = list(above[joint.parent])
            if joint.kind == "revolute":
                axis = np.asarray(joint.axis, dtype=float)
                if joint.name in ARM_JOINTS:
                    idx = ARM_JOINTS.index(joint.name)
                    z = R @ ca.SX(axis)
                    w = w + z * qd[idx]
                    al = al + z * u[idx]
                    R = R @ axis_rotation(axis, q[idx])
                    anc.append(idx)
                    axis_world[idx], joint_origin[idx] = z, p
                else:
                    R = R @ axis_rotation(axis, fingers[joint.name])
            rot[joint.child], pos[joint.child] = R, p
            omega[joint.child], alpha[joint.child], acc[joint.child] = w, al, a
            above[joint.child] = anc
        g0 = ca.SX(np.asarray(GRAVITY, dtype=float))
        tau = [ca.SX(0)] * N_JOINTS
        kinetic = ca.SX(0)
        for link in desc.links:
            if link.body is None:
                continue
            R, w, al = rot[link.name], omega[link.name], alpha[link.name]
            c = pos[link.name] + R @ ca.SX(np.asarray(link.body.com, dtype=float))
            inertia = ca.SX(np.diag(link.body.inertia))
            # Newton-Euler at qd = 0: force and moment about the COM, summed onto every
            # joint above the body (tau_j = z_j . (n + (c - p_j) x f)).
            f = link.body.mass * (acc[link.name] + ca.cross(al, c - pos[link.name]) - g0)
            n = R @ (inertia @ (R.T @ al))
            for j in above[link.name]:
                tau[j] = tau[j] + ca.dot(axis_world[j], n + ca.cross(c - joint_origin[j], f))
            v = ca.jtimes(c, q, qd)
            w_body = R.T @ w
            kinetic += 0.5 * link.body.mass * ca.dot(v, v) + 0.5 * ca.dot(w_body, inertia @ w_body)
        static = ca.vertcat(*tau)
        momentum = ca.gradient(kinetic, qd)  # D(q) qd
        cor = ca.jtimes(momentum, q, qd) - ca.gradient(kinetic, q)
        self.static = ca.Function("torque_static", [q, u], [static], ["q", "u"], ["tau"])
        self.coriolis = ca.Function("coriolis", [q, qd], [cor], ["q", "qd"], ["c"])
        self.full = ca.Function(
            "torque_full", [q, qd, u], [static + cor], ["q", "qd", "u"], ["tau"]
        )
