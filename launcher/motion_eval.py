"""The result of a moving-object episode (issue 17): the task, the time to grasp, the
prediction error, and the benchmark's end-of-path rule.

The field's dynamic-grasping benchmark (Akinola et al., IROS 2021) fails an episode
whose object reached the end of its path before the grasp; here the grasp is the end of
segment 2 (the fingers closed), and an episode that grasped only after the support had
stopped fails with that reason, whatever the lift. Everything is judged from the sim's
truth and the logs of :class:`launcher.observer.Observer` (never fed back).
"""

from __future__ import annotations

import math

import numpy as np

from launcher.evaluation import nearest_sample as nearest
from models.motion import episode_task
from models.prediction import predict_pose

__all__ = ["PREDICTION_AHEAD_S", "apply_end_of_path", "motion_block", "prediction_errors"]

PREDICTION_AHEAD_S = 1.0  # [s] the horizon of the reported prediction error
_TRUTH_MATCH_S = 0.03  # [s] a truth sample this close to the predicted time is taken


def _nearest(log_: list, t: float, tol: float):
    """The entry of a (stamp, ...) log nearest to t [s], None when none is within tol."""
    entry = nearest(log_, t)
    return entry if entry is not None and abs(entry[0] - t) <= tol else None


def prediction_errors(estimate_log: list, velocity_log: list, truth_log: list,
                      t_until: float, ahead_s: float = PREDICTION_AHEAD_S) -> list[float]:
    """|p_predicted - p_true| [m] of the object origin ``ahead_s`` [s] after every logged
    estimate with a velocity (``models.prediction.predict_pose``), for the predicted times
    up to ``t_until`` [s sim] (the grasp: after it the object rides in the hand) with a
    truth sample within ``_TRUTH_MATCH_S``."""
    poses = {round(t, 6): H for t, H in estimate_log}
    out = []
    for t, v, w, turn in velocity_log:
        H = poses.get(round(t, 6))
        if H is None or t + ahead_s > t_until:
            continue
        truth = _nearest(truth_log, t + ahead_s, _TRUTH_MATCH_S)
        if truth is None:
            continue
        H_pred, _ = predict_pose(H, v, w, np.zeros((12, 12)), ahead_s, turn_rate=turn)
        out.append(float(np.linalg.norm(H_pred[:3, 3] - truth[1][:3, 3])))
    return out


def _stats_mm(values_m: list[float]) -> dict:
    if not values_m:
        return {"n": 0, "median": None, "p95": None}
    mm = np.asarray(values_m) * 1e3
    return {"n": len(mm), "median": float(np.median(mm)), "p95": float(np.percentile(mm, 95))}


def motion_block(spec: str, seed: int, transform_meet: np.ndarray, plan, obs,
                 H_est: np.ndarray | None = None, t_est: float | None = None) -> dict:
    """The ``motion`` block of result.json: the task (``models.motion.episode_task`` of
    ``seed`` and the meeting pose ``transform_meet``, as the sim draws it), when its
    path ends, the time to grasp (sim time from the episode's
    start to the end of segment 2), whether the path ended first, the error of the
    estimate's prediction ``PREDICTION_AHEAD_S`` ahead up to the grasp, and the error of
    the estimate the plan was asked on ``H_est`` against the truth at its time ``t_est``
    [s sim] (the still-object ``estimate_error_at_plan`` compares with the start pose)."""
    task = episode_task(spec, seed, transform_meet)
    seg = {s.name: s for s in plan.segments} if plan is not None else {}
    grasp = seg.get("grasp")
    t_closed = None if grasp is None else float(grasp.t_start + grasp.duration)
    end = task.end_time()
    with obs.lock:
        errors = prediction_errors(list(obs.estimate_log), list(obs.velocity_log),
                                   list(obs.truth_log),
                                   math.inf if grasp is None else float(grasp.t_start))
        at_plan = None
        if H_est is not None and t_est is not None:
            truth = _nearest(obs.truth_log, t_est, 0.05)  # one log period
            if truth is not None:
                at_plan = float(np.linalg.norm(H_est[:3, 3] - truth[1][:3, 3]) * 1e3)
    return {
        "spec": spec, "kind": task.kind, "speed_mps": task.speed,
        "speed_end_mps": task.speed_end, "heading_deg": math.degrees(task.heading),
        "path_end_s": None if math.isinf(end) else end,
        "time_to_grasp_s": t_closed,
        "path_ended_before_grasp": bool(t_closed is not None and t_closed > end),
        "prediction_error_1s_mm": _stats_mm(errors),
        "estimate_error_at_plan_mm": at_plan,
    }


def apply_end_of_path(result: dict) -> None:
    """The benchmark's rule: an object whose path ended before the grasp is a failure
    (said as the reason; the lift and the hold stay reported)."""
    block = result.get("motion") or {}
    if block.get("path_ended_before_grasp") and result.get("success"):
        result["success"] = False
        result["reason"] = (f"end of path: the support stopped at {block['path_end_s']:.2f} s, "
                            f"before the grasp at {block['time_to_grasp_s']:.2f} s")
