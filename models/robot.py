"""Arm kinematics and dynamics with pinocchio (Sec. 2.2, (2.1)-(2.14)).

``Robot`` loads the generated URDF (``models.urdf``), locks the finger joints at a
given hand configuration (default: the initial q_h,0 of Table A.3), and exposes the
7-DoF arm model: forward kinematics of every body, geometric Jacobians (2.6)-(2.8),
the mass matrix D(q) (2.12), gravity g(q), Coriolis C(q, qd) qd (2.13)-(2.14) and the
inverse dynamics D qdd + C qd + g (2.9) (RNEA). The camera and the hand are rigid
bodies fixed to link 7, merged into it by pinocchio.
"""

from __future__ import annotations

import threading

import numpy as np
import pinocchio as pin

from models.checks import finite_vector
from models.errors import ModelError
from models.params import GRAVITY, HAND
from models.robot_description import ARM_JOINTS, FINGER_JOINTS
from models.urdf import urdf_path

N_JOINTS = 7

# Public frame names -> URDF link names.
FRAMES: dict[str, str] = {
    "base": "iiwa_link_0",
    **{f"link{i}": f"iiwa_link_{i}" for i in range(1, 8)},
    "flange": "flange",
    "camera": "camera",
    "hand": "hand",
}


class RobotError(ModelError):
    """Bad input to the robot model (wrong shape, NaN, unknown frame)."""


def _vector(x: np.ndarray | list[float], name: str, n: int = N_JOINTS) -> np.ndarray:
    return finite_vector(x, n, name, RobotError)


class Robot:
    """The iiwa 14 + SDH2 + camera as a 7-DoF rigid-body model (pinocchio).

    Args:
        q_h: the 7 finger coordinates [rad] at which the finger joints are locked
            (default: q_h,0 of Table A.3).
    """

    def __init__(self, q_h: np.ndarray | list[float] | None = None) -> None:
        self._urdf = urdf_path()
        full = pin.buildModelFromUrdf(str(self._urdf))
        q_h_lock = _vector(HAND.q_h0 if q_h is None else q_h, "q_h")
        q_full = pin.neutral(full)
        lock_ids = []
        for joint_name, k in FINGER_JOINTS:
            jid = full.getJointId(joint_name)
            q_full[full.joints[jid].idx_q] = q_h_lock[k]
            lock_ids.append(jid)
        self.model: pin.Model = pin.buildReducedModel(full, lock_ids, q_full)
        self.model.gravity.linear = np.asarray(GRAVITY, dtype=float)
        names = [self.model.names[i] for i in range(1, self.model.njoints)]
        if names != list(ARM_JOINTS):
            raise RobotError(f"unexpected joint order {names}")
        self._local = threading.local()  # one pin.Data per thread (see ``data``)
        self._frame_ids = {}
        for public, link in FRAMES.items():
            if not self.model.existFrame(link):
                raise RobotError(f"URDF lacks frame {link!r}")
            self._frame_ids[public] = self.model.getFrameId(link)
        self.q_h = q_h_lock

    @property
    def data(self) -> pin.Data:
        """The pinocchio workspace of the calling thread.

        Every call writes its results into a ``pin.Data``; one shared by two threads (a
        node's worker and a callback, a test's fake peer and the node) is a data race that
        makes results depend on timing. Each thread gets its own, made on first use."""
        data = getattr(self._local, "data", None)
        if data is None:
            data = self._local.data = self.model.createData()
        return data

    # ------------------------------------------------------------------ kinematics
    def urdf_path(self) -> str:
        """Path of the URDF this model was built from."""
        return str(self._urdf)

    @property
    def frames(self) -> tuple[str, ...]:
        """The frame names accepted by ``fk`` and ``jacobian``."""
        return tuple(self._frame_ids)

    def _frame_id(self, frame: str) -> int:
        try:
            return self._frame_ids[frame]
        except KeyError:
            raise RobotError(f"unknown frame {frame!r}; valid: {sorted(self._frame_ids)}") from None

    def fk(self, q: np.ndarray | list[float], frame: str = "flange") -> np.ndarray:
        """Homogeneous transform H_0^frame (2.2), (2.4)-(2.5): frame -> base, 4x4."""
        fid = self._frame_id(frame)
        pin.framesForwardKinematics(self.model, self.data, _vector(q, "q"))
        return self.data.oMf[fid].homogeneous.copy()

    def fk_all(self, q: np.ndarray | list[float]) -> dict[str, np.ndarray]:
        """H_0^frame of every public frame in one pass."""
        pin.framesForwardKinematics(self.model, self.data, _vector(q, "q"))
        return {
            name: self.data.oMf[fid].homogeneous.copy() for name, fid in self._frame_ids.items()
        }

    def jacobian(self, q: np.ndarray | list[float], frame: str = "flange") -> np.ndarray:
        """Geometric Jacobian [J_v; J_w] (2.6)-(2.8) of ``frame``'s origin in the base frame.

        Returns a 6x7 matrix with [v; w] = J qd, both expressed in frame 0.
        """
        fid = self._frame_id(frame)
        q = _vector(q, "q")
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        return pin.getFrameJacobian(
            self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).copy()

    def frame_velocity(
        self, q: np.ndarray | list[float], qd: np.ndarray | list[float], frame: str
    ) -> np.ndarray:
        """[v; w] of ``frame`` in the base frame [m/s, rad/s] (2.6)."""
        return self.jacobian(q, frame) @ _vector(qd, "qd")

    # -------------------------------------------------------------------- dynamics
    def mass_matrix(self, q: np.ndarray | list[float]) -> np.ndarray:
        """D(q) (2.12), symmetric positive definite, 7x7 [kg m^2]."""
        D = pin.crba(self.model, self.data, _vector(q, "q"))
        return np.triu(D) + np.triu(D, 1).T

    def gravity(self, q: np.ndarray | list[float]) -> np.ndarray:
        """g(q) of (2.9): the torque that holds the arm against gravity [N m]."""
        return pin.computeGeneralizedGravity(self.model, self.data, _vector(q, "q")).copy()

    def coriolis(self, q: np.ndarray | list[float], qd: np.ndarray | list[float]) -> np.ndarray:
        """C(q, qd) qd (2.13)-(2.14) [N m]."""
        q, qd = _vector(q, "q"), _vector(qd, "qd")
        return pin.nonLinearEffects(self.model, self.data, q, qd) - self.gravity(q)

    def coriolis_matrix(
        self, q: np.ndarray | list[float], qd: np.ndarray | list[float]
    ) -> np.ndarray:
        """C(q, qd) from the Christoffel symbols (2.13)-(2.14): dD/dt - 2C is skew."""
        return pin.computeCoriolisMatrix(
            self.model, self.data, _vector(q, "q"), _vector(qd, "qd")
        ).copy()

    def inverse_dynamics(
        self,
        q: np.ndarray | list[float],
        qd: np.ndarray | list[float],
        qdd: np.ndarray | list[float],
    ) -> np.ndarray:
        """tau = D(q) qdd + C(q, qd) qd + g(q) (2.9), by RNEA [N m]."""
        return pin.rnea(
            self.model, self.data, _vector(q, "q"), _vector(qd, "qd"), _vector(qdd, "qdd")
        ).copy()

    def forward_dynamics(
        self,
        q: np.ndarray | list[float],
        qd: np.ndarray | list[float],
        tau: np.ndarray | list[float],
    ) -> np.ndarray:
        """qdd = D^-1 (tau - C qd - g) (2.9), by ABA [rad/s^2]."""
        return pin.aba(
            self.model, self.data, _vector(q, "q"), _vector(qd, "qd"), _vector(tau, "tau")
        ).copy()
