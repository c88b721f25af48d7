"""Aiming at a moving object (issue 17): the pose the estimate predicts at the grasp time.

The offline plan's grasp happens at the end of segment 1, ``t_start + T1``, and T1 is a
decision variable of (4.44). The target therefore depends on the plan: the planner plans
for the pose predicted at ``t_start + T1_guess`` (T1's lower bound, where the
time-optimal (4.44) usually ends, Table A.8), and when the solved T1 differs, plans again
for the pose predicted at the solved T1 (a fixed point, at most ``MAX_T1_ITERATIONS``
plans; it stops once the grasp-time pose moved by less than ``T1_TOLERANCE_M``; a
second plan that fails leaves the first, whose small T1 mismatch the online updates
absorb).

When no grasp of the pose predicted at the guess is reachable (every grasp angle's hand
pose (4.10), (4.24) out of reach: the object has not yet come into reach, or is leaving
it), the grasp time is chosen instead (issue 17, "choose T1 so that the predicted pose is
reachable"): the later grasp times T1 = guess + k ``T1_SCAN_STEP_S`` up to Table A.8's
upper bound are tried in turn, each with T1 >= that time in (4.44), and the first that
plans is kept (a grasp pose (4.10) out of reach fails in the closed-form IK before any
NLP; a swing pose (4.24) out of reach only after (4.17), (4.19) of that grasp, so a
step costs from milliseconds to a few tenths of a second). An earlier grasp than the
guess is not possible: the guess is T1's lower bound.

The online loop (``services.planner.online_node``) predicts every estimate to the
current end of segment 1 in the same way (:func:`pose_at`). Pure: no bus.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from models.params import LIMITS
from models.prediction import predict_pose, predict_velocity
from services.planner.messages import pose_to_matrix

__all__ = ["MAX_T1_ITERATIONS", "T1_SCAN_STEP_S", "T1_TOLERANCE_M", "MovingTarget",
           "Observation", "aim", "observation", "out_of_reach", "plan_for_moving_target",
           "pose_at", "velocity_at"]

#: plans per request at most (the first guess and one correction)
MAX_T1_ITERATIONS = 2
#: [m] a re-plan for the solved T1 when its grasp-time pose moves by more than this
T1_TOLERANCE_M = 0.5e-3
#: [s] step of the grasp-time scan. CHOSEN: 0.25 s is 1.25 cm at 5 cm/s, finer than
#: the 4 cm stretch margin the reach test keeps (``PlannerConfig.reach_stretch_m``)
T1_SCAN_STEP_S = 0.25


@dataclass(frozen=True)
class MovingTarget:
    """An estimate of a moving object: its pose at ``stamp`` [s sim], its twist and the
    turn rate of its linear velocity (0: constant velocity)."""

    transform_object_to_base: np.ndarray  # 4x4 at ``stamp``
    linear_velocity: np.ndarray  # [m/s] base
    angular_velocity: np.ndarray  # [rad/s] base
    stamp: float  # [s sim]
    turn_rate: float = 0.0  # [rad/s] about base z (models.prediction, constant turn)

    @classmethod
    def of(cls, H: np.ndarray, linear: object, angular: object | None, stamp: float,
           turn_rate: float | None = None) -> MovingTarget:
        """From message fields (an angular velocity or turn rate not sent: zero)."""
        return cls(np.asarray(H, dtype=float), np.asarray(linear, dtype=float),
                   np.zeros(3) if angular is None else np.asarray(angular, dtype=float),
                   float(stamp), 0.0 if turn_rate is None else float(turn_rate))


def pose_at(target: MovingTarget, t: float) -> np.ndarray:
    """H_0^o predicted at sim time ``t`` [s] at constant velocity or turn
    (``predict_pose``); a time before the estimate's stamp gives the estimate's pose (no
    prediction back)."""
    H, _ = predict_pose(target.transform_object_to_base, target.linear_velocity,
                        target.angular_velocity, np.zeros((12, 12)),
                        max(0.0, t - target.stamp), turn_rate=target.turn_rate)
    return H


def velocity_at(target: MovingTarget, t: float) -> np.ndarray:
    """v [m/s] (base) predicted at sim time ``t`` [s]: the estimate's, turned by the turn
    rate over ``t - stamp`` (constant velocity: the estimate's)."""
    return predict_velocity(target.linear_velocity, target.turn_rate,
                            max(0.0, t - target.stamp))


def out_of_reach(outcome: object) -> bool:
    """Whether a ``PlanOutcome`` failed because no grasp of the pose was reachable: grasps
    were skipped as out of reach and no pass (4.17) -> (4.46) was attempted."""
    return (not getattr(outcome, "success", False)
            and getattr(outcome, "attempts", 0) == 0
            and getattr(outcome, "unreachable_grasps", 0) > 0)


def plan_for_moving_target(plan: Callable[[np.ndarray, np.ndarray, float | None], object],
                           target: MovingTarget, t_start: float,
                           t1_guess: float | None = None) -> tuple[object, np.ndarray, int]:
    """Plan for the pose at the grasp time (module docstring).

    ``plan(H_at_grasp, velocity, t1_min)`` runs the offline planner (T1 >= ``t1_min``
    [s] in (4.44); None: its own bound) and returns its ``PlanOutcome``. Returns (the
    last outcome, the pose it was planned for, the number of plans run)."""
    t1 = float(LIMITS.t1_range[0] if t1_guess is None else t1_guess)
    H = pose_at(target, t_start + t1)
    outcome = plan(H, velocity_at(target, t_start + t1), None)
    runs = 1
    t1_min: float | None = None
    if out_of_reach(outcome):
        for t1_scan in np.arange(t1 + T1_SCAN_STEP_S, LIMITS.t1_range[1], T1_SCAN_STEP_S):
            H_scan = pose_at(target, t_start + float(t1_scan))
            scan = plan(H_scan, velocity_at(target, t_start + float(t1_scan)), float(t1_scan))
            runs += 1
            if out_of_reach(scan):
                continue
            if getattr(scan, "success", False):
                outcome, H, t1_min = scan, H_scan, float(t1_scan)
            break  # reachable: planned, or failed for another reason (the first failure
            #        is reported then, it says why the guess failed)
    fixed = 0
    while fixed < MAX_T1_ITERATIONS - 1 and getattr(outcome, "success", False):
        t1_solved = float(outcome.durations[0])  # type: ignore[attr-defined]
        H_solved = pose_at(target, t_start + t1_solved)
        if np.linalg.norm(H_solved[:3, 3] - H[:3, 3]) <= T1_TOLERANCE_M:
            break
        again = plan(H_solved, velocity_at(target, t_start + t1_solved), t1_min)
        runs += 1
        fixed += 1
        if not getattr(again, "success", False):
            break  # keep the plan that solved: the online updates absorb the rest
        outcome, H = again, H_solved
    return outcome, H, runs


#: what the online loop keeps of an estimate: H_0^o (still) or a MovingTarget
Observation = np.ndarray | MovingTarget


def observation(msg: object, stamp: float, moving: bool) -> Observation:
    """What the online loop keeps of an ``ObjectPoseEstimate``: H_0^o, or, for a planner
    built for a moving target and an estimate with a velocity, the ``MovingTarget``."""
    H = pose_to_matrix(msg.pose_obj_in_base)  # type: ignore[attr-defined]
    linear = getattr(msg, "linear_velocity", None)
    if not moving or linear is None:
        return H
    return MovingTarget.of(H, linear, getattr(msg, "angular_velocity", None), stamp,
                           getattr(msg, "turn_rate", None))


def aim(obs: Observation, t_grasp: float
        ) -> tuple[np.ndarray, np.ndarray | None]:
    """The pose an update aims at (the one predicted at the grasp time ``t_grasp`` [s
    sim] for a moving target) and the object's velocity [m/s] (None: still)."""
    if isinstance(obs, MovingTarget):
        return pose_at(obs, t_grasp), velocity_at(obs, t_grasp)
    return obs, None
