"""The grasp angle online: recover phi_g of a plan, move its hand poses, re-select it.

The hand poses of the plan are fixed in the grasp frame g (4.10), (4.24): the hand at
T1 is H_0^h = H_0^o H_o^g(phi_g) [I, -p_h^G(q_h,0)], and every swing pose (4.24) is a
function of the finger trajectory in g. So a new object pose H_0^o' with a new grasp
angle phi_g' moves every hand pose of the plan rigidly by

    Delta = H_0^o' H_o^g(phi_g') H_o^g(phi_g)^-1 (H_0^o)^-1            (4.4), (4.9)

(with phi_g' = phi_g this is the pure object motion H_0^o' (H_0^o)^-1). When the moved
hand pose at the old phi_g is out of reach, ``reselect`` takes the nearest grasp angle
in [0, 110 deg] (4.7c) whose hand poses at the start and at the end of the swing have a
closed-form IK solution: the nearest reachable, feasible grasp of the moved object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.grasp_object import GRASP_POINT_OBJECT, PHI_G_RANGE, transform_grasp_to_object
from models.hand import finger_points
from models.params import HAND
from services.planner.errors import IKError
from services.planner.ik import hand_ik

__all__ = ["PlanGrasp", "Regrasp", "hand_motion", "plan_grasp", "reselect"]

#: the grasp point G in the hand frame with the fingers open (q_h,0) [m]
_P_G0 = finger_points(np.asarray(HAND.q_h0))["G"]
#: R_o^g(0) = Rz(-pi) Rx(-pi/2) (4.4)
_R_A = transform_grasp_to_object(0.0)[:3, :3]


@dataclass(frozen=True)
class PlanGrasp:
    """The grasp of a plan: phi_g [rad] and g or g~ (``flipped``, (4.8))."""

    phi_g: float
    flipped: bool


def plan_grasp(transform_object_to_base: np.ndarray, transform_hand_to_base_t1: np.ndarray,
               tol: float = 1e-6) -> PlanGrasp | None:
    """phi_g and g / g~ of a plan from its object pose H_0^o and its hand pose at T1
    (4.10); None when the hand pose is not a grasp (4.4), (4.9) of that object (the grasp
    point off by more than ``tol`` [m] or the rotation not R_o^g(phi) within ``tol``)."""
    H_o = np.asarray(transform_object_to_base, dtype=float)
    H_h = np.asarray(transform_hand_to_base_t1, dtype=float)
    R_og = H_o[:3, :3].T @ H_h[:3, :3]  # R_o^g = R_o^h at T1 (4.10)
    p_og = H_o[:3, :3].T @ (H_h[:3, 3] + H_h[:3, :3] @ _P_G0 - H_o[:3, 3])
    M = _R_A.T @ R_og  # Ry(phi) for g, Ry(phi) Rz(pi) for g~ (4.8)
    phi, flipped = float(np.arctan2(M[0, 2], M[2, 2])), bool(M[1, 1] < 0.0)
    ref = transform_grasp_to_object(phi, flipped)
    if (np.abs(ref[:3, :3] - R_og).max() > tol
            or np.abs(p_og - GRASP_POINT_OBJECT).max() > tol):
        return None
    return PlanGrasp(phi, flipped)


def hand_motion(H_new: np.ndarray, phi_new: float, H_old: np.ndarray, phi_old: float,
                flipped: bool) -> np.ndarray:
    """Delta (module docstring): the rigid motion of the plan's hand poses [4x4, base]."""
    T_new = H_new @ transform_grasp_to_object(phi_new, flipped)
    T_old = H_old @ transform_grasp_to_object(phi_old, flipped)
    return T_new @ np.linalg.inv(T_old)


@dataclass(frozen=True)
class Regrasp:
    """A re-selected grasp angle phi_g [rad] and the IK of the moved grasp pose."""

    phi_g: float
    q_end: np.ndarray  # (7,) [rad] the approach's new end (the hand at T1)
    tried: int  # grasp angles tested


def reselect(H_new: np.ndarray, phi: float, flipped: bool, H_ref: np.ndarray,
             hand_t1: np.ndarray, q_t1: np.ndarray, hand_t2: np.ndarray, q_t2: np.ndarray,
             margin: float, step: float, max_change: float,
             q6_max: tuple[float | None, float | None] = (None, None)) -> Regrasp | None:
    """The nearest grasp angle phi' to ``phi`` (steps of ``step`` [rad] alternately up
    and down, |phi' - phi| <= ``max_change``, inside [0, 110 deg] (4.7c)) at which the
    hand poses at T1 (``hand_t1`` moved by Delta) and at T1 + T2 (``hand_t2``, the
    swing's end) have IK solutions within q_max (1 - ``margin``) near ``q_t1`` and
    ``q_t2`` (and |q6| within ``q6_max`` [rad] at each, when given). ``H_ref``,
    ``phi``: the pose and angle the hand poses were made for. None when no angle within
    ``max_change`` qualifies."""
    lo, hi = PHI_G_RANGE
    tried = 0
    for k in range(1, int(np.floor(max_change / step + 1e-9)) + 1):
        for cand in (phi + k * step, phi - k * step):
            if not lo <= cand <= hi:
                continue
            tried += 1
            dH = hand_motion(H_new, cand, H_ref, phi, flipped)
            try:
                q_end = hand_ik(dH @ hand_t1, q_t1, margin, q6_max=q6_max[0])
                hand_ik(dH @ hand_t2, q_t2, margin, q6_max=q6_max[1])
            except IKError:
                continue
            return Regrasp(float(cand), q_end, tried)
    return None
