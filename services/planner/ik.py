"""Inverse kinematics of a hand pose (4.24): closed form (``hand_ik``) and numerical.

``hand_ik`` is the planner's IK everywhere (offline grasp selection and swing nodes,
online updates): the exact closed-form solution of ``models.ik`` (arm angle, Shimizu
2008; docs/ik.md) nearest a reference configuration, inside the joint limits shrunk
by a relative margin, or an ``IKError`` when the pose is out of reach.

``solve_hand_ik`` is the numerical damped-least-squares IK (pinocchio) the planner
used before; kept for comparison (``bench.ik``) and for frames or refinements the
closed form does not cover. The 7-DoF arm is redundant: the solution nearest to a
reference configuration is taken by a null-space step towards it, seeded from that
reference. Joint limits are kept by clipping each step into the limits shrunk by
``limit_margin``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from models import ik as closed_form
from models.params import LIMITS
from models.robot import FRAMES, Robot
from services.planner.errors import IKError

__all__ = ["hand_ik", "solve_hand_ik"]


def hand_ik(target: np.ndarray, q_ref: np.ndarray | None, margin: float = 0.0,
            frame: str = "hand", stretch_margin: float = 0.0,
            q6_max: float | None = None) -> np.ndarray:
    """q (7,) [rad] with H_0^frame(q) = ``target`` (4x4, base frame) exactly, nearest
    ``q_ref`` (``models.ik.solve``), with every joint inside q_max (1 - ``margin``), the
    wrist at least ``stretch_margin`` [m] short of full stretch (|W - S| <= R_OUT -
    stretch_margin) and, when given, |q6| <= ``q6_max`` [rad] (the wrist bound,
    ``models.params.WRIST_FOLD_MAX_DEG``: a solution nearest q_ref that folds further
    is refused, not searched past).

    Raises:
        IKError: out of reach (``distance`` [m] outside the reach shell; for the
            joint-limit excess read ``__cause__.limit_violation``, ~50 ms), the wrist
            folded beyond ``q6_max``, or a bad target.
    """
    q = _hand_ik(target, q_ref, margin, frame, stretch_margin)
    if q6_max is not None and abs(q[5]) > q6_max:
        raise IKError(f"{frame} pose folds the wrist: |q6| = {np.degrees(abs(q[5])):.2f} deg"
                      f" > {np.degrees(q6_max):.2f} deg")
    return q


def _hand_ik(target: np.ndarray, q_ref: np.ndarray | None, margin: float, frame: str,
             stretch_margin: float) -> np.ndarray:
    """:func:`hand_ik` without the wrist bound."""
    try:
        if stretch_margin > 0.0:
            d = closed_form.wrist_distance(target, frame)
            if d > closed_form.R_OUT - stretch_margin:
                raise IKError(f"{frame} pose within the stretch margin: |W - S| = {d:.4f} m > "
                              f"{closed_form.R_OUT:.3f} - {stretch_margin:.3f} m",
                              max(d - closed_form.R_OUT, 0.0), 0.0)
        return closed_form.solve(target, frame, q_ref, margin)
    except closed_form.Unreachable as exc:  # its limit_violation stays lazy (__cause__)
        raise IKError(f"{frame} pose out of reach: {exc}", exc.distance) from exc
    except closed_form.IKError as exc:
        raise IKError(f"bad IK target: {exc}") from exc


def pose_error(robot: Robot, q: np.ndarray, target: np.ndarray, frame: str) -> np.ndarray:
    """6-vector [position error; rotation error (log3)] of ``frame`` w.r.t. ``target`` (base)."""
    H = robot.fk(q, frame)
    e_p = target[:3, 3] - H[:3, 3]
    e_r = pin.log3(target[:3, :3] @ H[:3, :3].T)
    return np.concatenate([e_p, e_r])


class _Kinematics:
    """Pose error and Jacobian of one frame straight from pinocchio (the same as
    ``pose_error`` / ``Robot.jacobian``, without their per-call input checks: the IK
    evaluates them ~20 times per solve)."""

    def __init__(self, robot: Robot, frame: str, target: np.ndarray) -> None:
        self.model, self.data = robot.model, robot.data
        self.fid = robot.model.getFrameId(FRAMES[frame])
        self.p_t = np.asarray(target[:3, 3], dtype=float)
        self.R_t = np.asarray(target[:3, :3], dtype=float)

    def error(self, q: np.ndarray) -> np.ndarray:
        pin.forwardKinematics(self.model, self.data, q)
        H = pin.updateFramePlacement(self.model, self.data, self.fid)
        return np.concatenate([self.p_t - H.translation, pin.log3(self.R_t @ H.rotation.T)])

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        return pin.computeFrameJacobian(self.model, self.data, q, self.fid,
                                        pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)


_EYE6, _EYE7 = np.eye(6), np.eye(7)


def _dls(
    robot: Robot, target: np.ndarray, q: np.ndarray, q_ref: np.ndarray, frame: str,
    tol: float, max_iter: int, null_gain: float, q_max: np.ndarray,
) -> tuple[np.ndarray, float]:
    """Levenberg-Marquardt style DLS with a backtracking step; returns (q, |error|).

    Step dq = J' (J J' + lambda I)^-1 e (damped least squares on the 6-D pose error of
    (4.24)) plus a null-space pull (I - J+ J)(q_ref - q) null_gain; lambda shrinks
    (x 0.3) after an accepted step and grows (x 10) after a rejected one.
    """
    kin = _Kinematics(robot, frame, target)
    err = kin.error(q)
    norm = float(np.linalg.norm(err))
    damping = 1e-3
    for _ in range(max_iter):
        if norm < tol:
            break
        J = kin.jacobian(q)
        J_pinv = J.T @ np.linalg.solve(J @ J.T + damping * _EYE6, _EYE6)
        step = J_pinv @ err
        null = (_EYE7 - J_pinv @ J) @ (q_ref - q) * null_gain
        accepted = False
        # the null-space pull (towards q_ref) first; near the solution the damped
        # projector I - J+ J leaks O(damping) of it into the task error, which could
        # reject every scaled step and stall at |e| ~ 1e-6: then the task step alone
        for with_null in (True, False):
            for scale in (1.0, 0.5, 0.25, 0.1):
                dq = scale * (step + null) if with_null else scale * step
                q_new = np.clip(q + dq, -q_max, q_max)
                err_new = kin.error(q_new)
                n_new = float(np.linalg.norm(err_new))
                if n_new < norm:
                    q, err, norm, accepted = q_new, err_new, n_new, True
                    break
            if accepted:
                break
        damping = max(damping * 0.3, 1e-8) if accepted else damping * 10.0
        if damping > 1e3:
            break
    return q, norm


def solve_hand_ik(
    robot: Robot,
    target: np.ndarray,
    q_seed: np.ndarray,
    q_ref: np.ndarray | None = None,
    frame: str = "hand",
    tol: float = 1e-8,
    max_iter: int = 150,
    null_gain: float = 0.05,
    limit_margin: float = 0.02,
    extra_seeds: int = 4,
    rng_seed: int = 0,
) -> np.ndarray:
    """q with H_0^frame(q) = ``target`` (4x4), locally nearest to ``q_ref``.

    Tries ``q_seed`` first, then ``extra_seeds`` deterministic perturbations of it.

    Raises:
        IKError: no convergence to ``tol`` (norm of the 6-D error, m and rad).
    """
    q_max = np.asarray(LIMITS.q_max) * (1.0 - limit_margin)
    seed = np.clip(np.asarray(q_seed, dtype=float), -q_max, q_max)
    q_ref = seed if q_ref is None else np.asarray(q_ref, dtype=float)
    rng = np.random.default_rng(rng_seed)
    best = np.inf
    for attempt in range(1 + extra_seeds):
        start = seed if attempt == 0 else np.clip(seed + rng.normal(0.0, 0.3, 7), -q_max, q_max)
        q, norm = _dls(robot, target, start.copy(), q_ref, frame, tol, max_iter, null_gain, q_max)
        best = min(best, norm)
        if norm < tol * 10:
            return q
    raise IKError(f"IK of {frame} did not converge: |error| = {best:.2e}")
