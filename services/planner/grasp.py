"""The grasp problems of Sec. 4.1: grasp angle (4.7), g or g~ (4.8)-(4.13), final grasp
state (4.14)-(4.17).

Pure functions of the object pose H_0^o (no I/O). Frames: the object frame o and grasp
frame g of ``models.grasp_object``; the hand frame h and camera frame c of
``models.robot``; p_h^G(q_h) is the grasp point G of ``models.hand.finger_points``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from models.grasp_object import GRASP_POINT_OBJECT, PHI_G_RANGE, rotation_object_to_grasp
from models.hand import (
    HandError,
    feasibility,
    feasibility_casadi,
    feasibility_of_grasp,
    finger_points,
    grasp_to_joints,
    joints_to_grasp_casadi,
)
from models.params import HAND, LIMITS
from models.robot import Robot
from services.planner.finger_reach import grid_reach
from services.planner.solver import NlpProblem, NlpSolver, SolveResult

__all__ = [
    "GraspCandidate",
    "GraspStateProblem",
    "GraspStateResult",
    "choose_grasp",
    "finger_reach",
    "s_zgh",
    "build_grasp_state_nlp",
    "grasp_angles_by_preference",
    "grasp_candidates",
    "optimal_grasp_angle",
    "rot_x",
    "transform_hand_to_camera",
]

E_Z = np.array([0.0, 0.0, 1.0])


def rot_x(angle: float) -> np.ndarray:
    """R_x(angle) (2.1c)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def optimal_grasp_angle(rotation_object_to_base: np.ndarray) -> tuple[float, float]:
    """phi_g of (4.7): maximise s_zg^2, s_zg = e_z' R_0^o R_o^g(phi_g) e_z (4.5)-(4.6).

    R_o^g e_z = [-sin phi, -cos phi, 0] (4.4), so s_zg = -(a sin phi + b cos phi) with
    a, b the z-row entries of R_0^o: a smooth 1-D problem whose global optimum over
    [0, 110 deg] (4.7c) lies at an end or at a stationary point tan phi = a / b. It is
    solved exactly by comparing those candidates (no iterative solver needed).
    Returns (phi_g [rad], s_zg).
    """
    R = np.asarray(rotation_object_to_base, dtype=float)
    a, b = R[2, 0], R[2, 1]
    lo, hi = PHI_G_RANGE
    cands = [lo, hi]
    base = float(np.arctan2(a, b))
    for k in range(-2, 3):
        phi = base + k * np.pi / 2  # stationary points of (a sin + b cos)^2
        if lo <= phi <= hi:
            cands.append(phi)
    vals = [(a * np.sin(p) + b * np.cos(p)) ** 2 for p in cands]
    phi = float(cands[int(np.argmax(vals))])
    return phi, float(-(a * np.sin(phi) + b * np.cos(phi)))


def grasp_angles_by_preference(rotation_object_to_base: np.ndarray, step: float
                               ) -> list[float]:
    """The grasp angles phi_g [rad] of (4.7c) in the order of (4.7a): the optimum of
    ``optimal_grasp_angle`` first, then a grid of ``step`` [rad] over [0, 110 deg] by
    decreasing s_zg^2 (ties: the angle nearer the optimum first).

    The first reachable one is (4.7) with the reachability of the hand pose (4.10) as
    an extra constraint (``OfflinePlanner``); the grid resolves it to ``step``.
    """
    R = np.asarray(rotation_object_to_base, dtype=float)
    a, b = R[2, 0], R[2, 1]
    phi_opt, _ = optimal_grasp_angle(R)
    lo, hi = PHI_G_RANGE
    grid = np.linspace(lo, hi, int(np.ceil((hi - lo) / step)) + 1)
    value = (a * np.sin(grid) + b * np.cos(grid)) ** 2
    order = np.lexsort((np.abs(grid - phi_opt), -np.round(value, 12)))
    return [phi_opt] + [float(grid[i]) for i in order if abs(grid[i] - phi_opt) > 1e-9]


def transform_hand_to_camera(robot: Robot | None = None) -> np.ndarray:
    """H_h^c = (H_7^h)^-1 H_7^c (4.11), constant (both frames are fixed to link 7)."""
    robot = robot or Robot()
    q = np.zeros(7)
    return np.linalg.inv(robot.fk(q, "hand")) @ robot.fk(q, "camera")


@dataclass(frozen=True)
class GraspCandidate:
    """Hand pose at the start of the grasp (t = T1) for grasp frame g or g~ (4.10)-(4.12)."""

    flipped: bool  # False: g, True: g~ (4.8)
    rotation_grasp_to_base: np.ndarray  # R_0^g (or R_0^g~)
    grasp_point_base: np.ndarray  # d_0^g (4.9) [m]
    transform_hand_to_base: np.ndarray  # H_0^h at T1 (4.10)
    transform_camera_to_base: np.ndarray  # H_0^c at T1 (4.12)


def grasp_candidates(
    transform_object_to_base: np.ndarray, phi_g: float, hand_to_camera: np.ndarray
) -> tuple[GraspCandidate, GraspCandidate]:
    """The two hand poses of (4.10a), (4.10b) and their camera poses (4.11)-(4.12)."""
    H_o = np.asarray(transform_object_to_base, dtype=float)
    R_o, d_o = H_o[:3, :3], H_o[:3, 3]
    d_g = d_o + R_o @ GRASP_POINT_OBJECT  # (4.9)
    p_G = finger_points(np.asarray(HAND.q_h0))["G"]
    out = []
    for flipped in (False, True):
        R_g = R_o @ rotation_object_to_grasp(phi_g, flipped)
        H_h = np.eye(4)
        H_h[:3, :3] = R_g
        H_h[:3, 3] = d_g - R_g @ p_G  # (4.10)
        out.append(GraspCandidate(flipped, R_g, d_g, H_h, H_h @ hand_to_camera))
    return out[0], out[1]


def choose_grasp(
    cands: tuple[GraspCandidate, GraspCandidate], reading: str
) -> list[GraspCandidate]:
    """(4.13): order the two candidates, preferred first.

    ``"norm"``: as printed, g if ||d_0^c|| > ||d_0^c~||; ``"height"``: the candidate
    whose camera is higher above the support plane (z of d_0^c).
    """
    if reading == "norm":
        key = [np.linalg.norm(c.transform_camera_to_base[:3, 3]) for c in cands]
    elif reading == "height":
        key = [c.transform_camera_to_base[2, 3] for c in cands]
    else:
        raise ValueError(f"grasp_choice must be 'norm' or 'height', got {reading!r}")
    return [cands[0], cands[1]] if key[0] > key[1] else [cands[1], cands[0]]


def s_zgh(rotation_hand_to_base_t1: np.ndarray, q_G: np.ndarray) -> float:
    """s_zGh (4.14)-(4.16): height of the hand origin above G at t = T1 + T2 [m]."""
    R_t2 = np.asarray(rotation_hand_to_base_t1) @ rot_x(-q_G[1])  # (4.14)
    p = np.array([HAND.l1, q_G[2], q_G[3]])
    return float(-E_Z @ R_t2 @ p)  # (4.15), (4.16)


def finger_reach(fraction: float | None, t2: float, n_grasp: int | None = None,
                 acc_margin: float = 0.0, vel_margin: float = 0.0) -> np.ndarray | None:
    """Largest |q_h,T2 - q_h,0| per moving joint (q_h2, q_h3, q_h6, q_h7) [rad] that a
    rest-to-rest motion in T2 can cover, times ``fraction``; None when not limited.

    ``n_grasp`` None: the continuous bang-bang stroke a T2^2 / 4 under the acceleration
    bounds of Table A.8. ``n_grasp`` = N_G: the stroke that the grid of (4.19) allows
    (``services.planner.finger_reach.grid_reach``) under the bounds (4.19e), (4.19f) as
    the finger NLP sets them, i.e. shrunk by ``acc_margin`` and ``vel_margin``.
    """
    if fraction is None:
        return None
    idx = [1, 2, 5, 6]
    if n_grasp is None:
        a = np.asarray(LIMITS.qdd_h_max)[idx]
        return fraction * a * t2**2 / 4.0
    a = np.asarray(LIMITS.qdd_h_max)[idx] * (1.0 - acc_margin)
    v = np.asarray(LIMITS.qd_h_max)[idx] * (1.0 - vel_margin)
    return fraction * np.array([grid_reach(ai, vi, t2, n_grasp)
                                for ai, vi in zip(a, v, strict=True)])


def build_grasp_state_nlp(sign: float, reach: np.ndarray | None = None) -> NlpProblem:
    """(4.17): min sign * s_zGh^2 over q_G,T2 s.t. s_zGh >= 0, h_G <= 0, bounds, d_G = 0.

    Parameter p = R_0^h(T1) column-major (9). ``sign`` = -1 maximises s_zGh^2, +1
    minimises it (the two variants of (4.17a)).

    Formulation detail (same feasible set, smooth): the closed-form finger IK (2.35)
    has an infinite derivative where a discriminant (2.38) vanishes, which IPOPT hit
    as NaN Jacobians. So the four moving finger joints are extra variables tied to q_G
    by the smooth forward kinematics (2.23)-(2.29) (``joints_to_grasp``), and h_G is
    evaluated as h_G(q_h, q_G) (2.46). The solution is checked afterwards against the
    closed-form IK (the larger root of (2.35)) by ``GraspStateProblem.solve``.

    ``reach`` (optional, not in the thesis): bounds |q_h,T2 - q_h,0| per moving joint
    so that the finger problem (4.19) stays feasible in T2 (see ``finger_reach``);
    without it the optimum of (4.17) sits at a corner of the q_G box that the fingers
    cannot reach in 0.5 s under the acceleration bounds of Table A.8.
    """
    w = ca.SX.sym("w", 8)  # [d_G, phi_G, y_G, z_G, q_h2, q_h3, q_h6, q_h7]
    q_G = w[:4]
    q_h = ca.vertcat(HAND.q_h0[0], w[4], w[5], HAND.q_h0[3], HAND.q_h0[4], w[6], w[7])
    p = ca.SX.sym("R_0h", 9)
    R = ca.reshape(p, 3, 3)
    c, s = ca.cos(-w[1]), ca.sin(-w[1])
    Rx = ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    p_G = ca.vertcat(HAND.l1, w[2], w[3])
    s_z = -(R @ Rx @ p_G)[2]  # (4.14)-(4.16)
    fk = joints_to_grasp_casadi(q_h) - q_G  # (2.23)-(2.29)
    h = feasibility_casadi(q_h, q_G)  # (2.46)
    g = ca.vertcat(-s_z, h, fk)
    lbx = np.concatenate([LIMITS.q_g_min, [LIMITS.q_h_min[i] for i in (1, 2, 5, 6)]])
    ubx = np.concatenate([LIMITS.q_g_max, [LIMITS.q_h_max[i] for i in (1, 2, 5, 6)]])
    lbx[0] = ubx[0] = 0.0  # (4.17e)
    if reach is not None:
        q_h0 = np.asarray(HAND.q_h0)[[1, 2, 5, 6]]
        lbx[4:] = np.maximum(lbx[4:], q_h0 - reach)
        ubx[4:] = np.minimum(ubx[4:], q_h0 + reach)
    return NlpProblem(
        name="4.17", w=w, p=p, f=sign * s_z**2 * 100.0, g=g,
        lbg=np.concatenate([np.full(6, -np.inf), np.zeros(4)]),
        ubg=np.zeros(10), lbx=lbx, ubx=ubx,
        layout={"q_G": np.arange(4), "q_h": np.arange(4, 8)},
    )


def _feasible_grid(reach: np.ndarray | None) -> np.ndarray:
    """Feasible closed-finger grasp states on a grid of the Table A.8 box (initial guesses)."""
    lo, hi = LIMITS.q_g_min, LIMITS.q_g_max
    pts = []
    for phi in np.linspace(lo[1], hi[1], 9):
        for y in np.linspace(lo[2], hi[2], 13):
            for z in np.linspace(lo[3], hi[3], 5):
                qg = np.array([0.0, phi, y, z])
                if not np.all(feasibility_of_grasp(qg) <= -1e-9):
                    continue
                if reach is not None:
                    dq = grasp_to_joints(qg)[[1, 2, 5, 6]] - np.asarray(HAND.q_h0)[[1, 2, 5, 6]]
                    if np.any(np.abs(dq) > reach * 0.98):
                        continue
                pts.append(qg)
    return np.array(pts)


class GraspStateProblem:
    """(4.17) for both signs, built once; initial guess from a feasible grid."""

    def __init__(self, ipopt: dict | None = None, reach: np.ndarray | None = None) -> None:
        opts = {"tol": 1e-8, "max_iter": 200, **(ipopt or {})}
        self.solvers = {"max": NlpSolver(build_grasp_state_nlp(-1.0, reach), opts),
                        "min": NlpSolver(build_grasp_state_nlp(+1.0, reach), opts)}
        self.grid = _feasible_grid(reach)  # strictly feasible points
        if len(self.grid) == 0:
            raise RuntimeError("no feasible closed-finger grasp state on the grid")

    def solve(self, rotation_hand_to_base_t1: np.ndarray, variant: str) -> GraspStateResult:
        """Solve the (4.17) variant ``"max"`` or ``"min"`` for the hand orientation at T1."""
        R = np.asarray(rotation_hand_to_base_t1, dtype=float)
        vals = np.array([s_zgh(R, g) for g in self.grid])
        ok = vals >= 0.0
        if not np.any(ok):
            pick = int(np.argmax(vals))
        else:
            cand = np.where(ok)[0]
            pick = cand[np.argmax(vals[cand])] if variant == "max" else cand[np.argmin(vals[cand])]
        q_h0 = grasp_to_joints(self.grid[pick])
        w0 = np.concatenate([self.grid[pick], q_h0[[1, 2, 5, 6]]])
        res = self.solvers[variant].solve(R.ravel(order="F"), w0)
        q_G = res.w[:4].copy()
        q_G[0] = 0.0
        reason = ""
        q_h = None
        try:
            q_h = grasp_to_joints(q_G)  # (2.37), closed form, larger root
            branch = float(np.max(np.abs(q_h[[1, 2, 5, 6]] - res.w[4:])))
            if branch > 1e-4:
                reason = f"finger IK on the other branch (|dq_h| = {branch:.2e} rad)"
            elif np.any(feasibility(q_h, q_G) > 1e-7):
                reason = "h_G(q_G) > 0 at the solution"
        except HandError as exc:
            reason = str(exc)
        if not res.success and not reason:
            reason = f"IPOPT: {res.status}"
        return GraspStateResult(res, q_G, q_h, s_zgh(R, q_G), variant, reason)


@dataclass
class GraspStateResult:
    """Result of (4.17): the solver run, q_G,T2, q_h,T2 (2.37), s_zGh, variant, failure."""

    result: SolveResult
    q_G: np.ndarray
    q_h: np.ndarray | None
    s_zgh: float
    variant: str
    reason: str  # empty when solved

    @property
    def success(self) -> bool:
        return self.result.success and not self.reason
