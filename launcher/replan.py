"""A re-plan from rest during the plan lead (issue 17, item 3, its first step). Pure.

An offline plan for a moving object aims at the pose the estimate of its request
predicts at the grasp time. While the arm waits at rest for the plan's start (the
plan lead), later estimates can predict that pose centimetres away: a constant-turn
filter learns the turn of a circular path in the first seconds of watching (on the
recorded circular runs of docs/models.md the aim moved 37-86 mm during the lead),
and the online updates of segment 1 (Sec. 4.5) then have to absorb all of it; where
their QPs fail the fingers close off the object. So once, as late in the lead as the
solve allows, the launcher compares the newest estimate's prediction of the grasp-time
pose with the plan's aim and, when it moved more than :data:`REPLAN_SHIFT_M`, asks for
a new plan from the same rest state with the same start. A re-plan that fails or
would start late is refused by the planner and not published (the arm keeps its
plan, ``PlanOptions.latest_start_s``).

Not here: a re-plan from a moving state during segment 1 or 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.convert import matrix_from_pose
from models.prediction import predict_pose

__all__ = ["REPLAN_MARGIN_S", "REPLAN_SHIFT_M", "SOLVE_FACTOR", "ReplanCheck", "check_time",
           "grasp_time", "note_replan", "predicted_position", "replan_block", "replan_check",
           "wants_replan_check"]

#: [m] the grasp-time pose moved this far: re-plan. CHOSEN (``bench.lead_shift`` over
#: 30 recorded episodes, docs/models.md "A re-plan from rest"): none of the 13 whose aim
#: moved at most 10 mm in the lead had a failed segment-1 QP, 3 of the 17 above did
REPLAN_SHIFT_M = 0.010
#: [s sim] the check comes this long before the plan's start in the deterministic
#: lockstep (the sim waits for the solve; >= 2 x the controller's 50 ms lookahead)
REPLAN_MARGIN_S = 0.2
#: where the sim runs on while the plan is solved, the check leaves this many times the
#: first solve's wall time (plus the margin) before the start
SOLVE_FACTOR = 1.5


def grasp_time(plan) -> float:
    """[s sim] when a plan's grasp segment starts (the end of segment 1)."""
    for seg in plan.segments:
        if seg.name == "grasp":
            return float(seg.t_start)
    raise ValueError("the plan has no grasp segment")


def predicted_position(est, stamp: float, t: float) -> np.ndarray:
    """[m] (base) the object origin that the estimate ``est`` of sim time ``stamp`` [s]
    predicts at ``t`` [s] (constant velocity or turn, ``models.prediction``; an estimate
    without a velocity: its own position)."""
    H = matrix_from_pose(est.pose_obj_in_base)
    if getattr(est, "linear_velocity", None) is None:
        return H[:3, 3].copy()
    w = est.angular_velocity if est.angular_velocity is not None else (0.0, 0.0, 0.0)
    H_t, _ = predict_pose(H, est.linear_velocity, w, np.zeros((12, 12)),
                          max(0.0, t - stamp), turn_rate=est.turn_rate or 0.0)
    return H_t[:3, 3]


def check_time(t_start: float, sync: bool, solve_wall_s: float | None) -> float:
    """[s sim] the latest time of the check before a plan starting at ``t_start``: the
    margin before it in the deterministic lockstep; otherwise also
    :data:`SOLVE_FACTOR` times the first solve's wall time ``solve_wall_s`` [s]."""
    if sync:
        return t_start - REPLAN_MARGIN_S
    return t_start - REPLAN_MARGIN_S - SOLVE_FACTOR * float(solve_wall_s or 0.0)


@dataclass(frozen=True)
class ReplanCheck:
    """The check of one plan against a newer estimate: how far the grasp-time aim moved
    [m] and whether to re-plan."""

    stamp: float  # [s sim] of the newer estimate
    t_grasp: float  # [s sim]
    shift_m: float
    replan: bool
    aim_plan: tuple[float, float, float]  # [m] base, the plan's grasp-time object origin
    aim_now: tuple[float, float, float]  # [m] base, the newer estimate's

    def record(self) -> dict:
        """The result file's entry (``result["replan"]["checks"]``)."""
        return {"stamp": self.stamp, "t_grasp": self.t_grasp,
                "shift_mm": 1e3 * self.shift_m, "replan": self.replan,
                "aim_plan_m": list(self.aim_plan), "aim_now_m": list(self.aim_now)}


def replan_check(plan, est_plan, stamp_plan: float, est_now, stamp_now: float,
                 threshold_m: float = REPLAN_SHIFT_M) -> ReplanCheck:
    """Compare the grasp-time position that ``est_plan`` (the plan's request, at
    ``stamp_plan``) predicted with the one ``est_now`` (at ``stamp_now``) predicts."""
    t_grasp = grasp_time(plan)
    aim_plan = predicted_position(est_plan, stamp_plan, t_grasp)
    aim_now = predicted_position(est_now, stamp_now, t_grasp)
    shift = float(np.linalg.norm(aim_now - aim_plan))
    if not np.isfinite(shift):
        raise ValueError("non-finite predicted grasp position")
    return ReplanCheck(float(stamp_now), t_grasp, shift, shift > threshold_m,
                       tuple(float(x) for x in aim_plan), tuple(float(x) for x in aim_now))


def wants_replan_check(args, est) -> bool:
    """Whether the plan lead is checked: ``--replan on`` and an estimate with a velocity
    (a tracked moving object; a still object's aim does not move with time)."""
    return (getattr(args, "replan", "on") == "on"
            and getattr(est, "linear_velocity", None) is not None)


def replan_block(t_check: float) -> dict:
    """The result file's ``replan`` block before the check: its time [s sim], the checks
    made, the re-plans asked and made, why none was checked or made."""
    return {"check_time": float(t_check), "threshold_mm": 1e3 * REPLAN_SHIFT_M,
            "checks": [], "asked": 0, "made": 0, "skipped": None, "refused": None}


def note_replan(record: dict, plan, check: ReplanCheck) -> bool:
    """Count a re-plan's reply in ``record`` (:func:`replan_block`); True if it is the
    plan from now on, False if the planner refused it (the arm keeps its plan)."""
    record["asked"] += 1
    if plan.ok:
        record["made"] += 1
        record["new_revision"] = int(plan.revision)
        return True
    record["refused"] = f"({plan.failure.problem}) {plan.failure.reason}"
    return False
