"""The sim's own rigid-body model of the episode's robot: D(q) and C(q, qd) qd + g(q).

The sim needs the dynamics of the body it simulates (not the controller's nominal
model) in three places: the static equilibrium the flexible joints start in (2.19),
the watchdog's hold, and the implicit joint friction of a rigid arm. PyBullet's
``calculateInverseDynamics`` and ``calculateMassMatrix`` cannot give them: they build
an inverse-dynamics tree at the first call for a body and keep it, keyed by the
body's address. A ``changeDynamics`` after that call is not seen (measured: link 3's
mass times 1.2 changed g(q) by 0.0 N m), and a body loaded where a removed one lay
can find the old body's tree (a robot rebuilt with new centres of mass gave the
nominal g(q) exactly, in the full test suite only).

``OwnArmModel`` therefore computes them with pinocchio from the description of the
episode's body (``robot_assets.episode_description``: the nominal robot with the
episode's COM offsets, masses and inertias, the numbers PyBullet is given), fingers
as joints at their current angles and at rest, as before. ``tests/test_sim_own_model``
checks it against PyBullet's forward dynamics: a torque of g(q) keeps the arm at rest,
g(q) + D(q) qdd gives qdd.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from models.params import GRAVITY
from models.robot_description import ARM_JOINTS, FINGER_JOINTS, RobotDescription
from models.urdf import urdf_text


class OwnArmModel:
    """Full pinocchio model (arm and finger joints) of one robot description."""

    def __init__(self, description: RobotDescription) -> None:
        self.model: pin.Model = pin.buildModelFromXML(urdf_text(description))
        self.model.gravity.linear = np.asarray(GRAVITY, dtype=float)
        self.data: pin.Data = self.model.createData()
        #: velocity index of each arm joint (ARM_JOINTS order)
        self._arm_v = np.array([self.model.joints[self.model.getJointId(n)].idx_v
                                for n in ARM_JOINTS])
        #: (configuration index, q_h coordinate) of each finger joint
        self._fingers = [(self.model.joints[self.model.getJointId(n)].idx_q, k)
                         for n, k in FINGER_JOINTS]
        if self.model.nq != len(ARM_JOINTS) + len(FINGER_JOINTS):
            raise ValueError(f"unexpected joints {list(self.model.names)}")

    def _configuration(self, q: np.ndarray, qd: np.ndarray,
                       q_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q_full, v_full = np.zeros(self.model.nq), np.zeros(self.model.nv)
        q_full[self._arm_v] = q  # revolute joints: idx_q == idx_v
        v_full[self._arm_v] = qd
        for i, k in self._fingers:
            q_full[i] = q_h[k]
        return q_full, v_full

    def dynamics(self, q: np.ndarray, qd: np.ndarray,
                 q_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(D(q) [kg m^2] 7x7, C(q, qd) qd + g(q) [N m]) of the arm (2.9)-(2.14) at arm
        angles q [rad] and speeds qd [rad/s], fingers at q_h [rad] and at rest."""
        q_full, v_full = self._configuration(q, qd, q_h)
        full = pin.crba(self.model, self.data, q_full)
        full = np.triu(full) + np.triu(full, 1).T
        bias = pin.rnea(self.model, self.data, q_full, v_full, np.zeros(self.model.nv))
        idx = self._arm_v
        return full[np.ix_(idx, idx)].copy(), bias[idx].copy()

    def gravity(self, q: np.ndarray, q_h: np.ndarray) -> np.ndarray:
        """g(q) [N m] of the arm (2.9), fingers at q_h [rad]."""
        q_full, _ = self._configuration(q, np.zeros(len(ARM_JOINTS)), q_h)
        return pin.computeGeneralizedGravity(self.model, self.data, q_full)[self._arm_v].copy()
