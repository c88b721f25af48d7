"""One pose of the offline planner's Monte-Carlo study (thesis Sec. 6.3, Table 6.1,
issue 16): the printed formulation's pass, the single pass and the retries of a
variant, and each failure's cause. Pure: no I/O. ``bench.offline_planning`` runs it in
process or asks a pool of planner services (``planner/study_request``,
:class:`StudyPlanners`) for one row per pose.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

import numpy as np

from models.grasp_object import random_object_pose
from models.params import SCENARIO
from services.planner.config import PlannerConfig
from services.planner.grasp import choose_grasp, grasp_candidates, optimal_grasp_angle
from services.planner.outcome import PlanOutcome, record_of
from services.planner.planner import PROBLEMS, OfflinePlanner
from services.planner.solver import wall_time_stops

__all__ = ["VARIANTS", "StudyPlanners", "failure_cause", "plan_pose", "pose_parameters",
           "study_config"]

Variant = Literal["default", "thesis", "thesis-literal", "thesis-robot"]
#: the planner configurations a study can run, by name
VARIANTS = {"default": PlannerConfig, "thesis": PlannerConfig.thesis,
            "thesis-literal": PlannerConfig.thesis_literal,
            "thesis-robot": PlannerConfig.thesis_robot}


def pose_parameters(seed: int) -> dict[str, float]:
    """The draws of (6.3) behind ``random_object_pose(seed)`` (same generator order)."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(SCENARIO.object_xyz_min, SCENARIO.object_xyz_max)
    ag = SCENARIO.object_alpha_gamma_max
    alpha, gamma = rng.uniform(-ag, ag, size=2)
    beta = rng.uniform(-SCENARIO.object_beta_max, SCENARIO.object_beta_max)
    return {"x": float(pos[0]), "y": float(pos[1]), "z": float(pos[2]),
            "alpha_deg": float(np.degrees(alpha)), "beta_deg": float(np.degrees(beta)),
            "gamma_deg": float(np.degrees(gamma))}


def failure_cause(out: PlanOutcome) -> str | None:
    """Why a plan failed, in classes: ``"<problem>: IK"`` (a hand pose (4.10), (4.24)
    out of reach, or no reachable grasp), ``"<problem>: IPOPT <status>"``,
    ``"verification: <checks>"``, ``"4.44: object not in the image at k = 0"``,
    ``"deadline"``, else ``"<problem>: <reason>"``; None when it succeeded."""
    if out.success:
        return None
    problem, reason = str(out.failed_problem), out.reason
    if reason == "deadline":
        return "deadline"
    if problem == "verification":
        checks = getattr(out.verification, "violations", None) or [reason]
        return "verification: " + ", ".join(checks)
    if "not in the image at the start pose" in reason:
        return "4.44: object not in the image at k = 0"
    rec = out.records.get(problem)
    if ("unreachable" in reason or "out of reach" in reason or reason.startswith("IK")
            or (rec is not None and rec.status == "ik_failed")):
        return f"{problem}: IK"
    if rec is not None and rec.reason.startswith("IPOPT"):
        return f"{problem}: IPOPT {rec.status}"
    return f"{problem}: {reason[:80]}"


def _solved(out: PlanOutcome) -> dict[str, bool]:
    return {p: bool(p in out.records and out.records[p].success) for p in PROBLEMS}


def _brief(out: PlanOutcome) -> dict:
    """The fields of one plan that the summary counts."""
    solved = _solved(out)
    return {"solved": solved, "all_solved": all(solved.values()), "verified": bool(out.success),
            "failed_problem": out.failed_problem, "cause": failure_cause(out),
            "reason": out.reason[:200], "wall_s": out.wall_time_s, "attempts": out.attempts}


def _finger_problems_without_ik(planner: OfflinePlanner, H_o: np.ndarray,
                                out: PlanOutcome) -> None:
    """Where the printed pass stopped at the robot IK of its grasp pose before (4.17),
    solve (4.17) and (4.19) for that grasp anyway (they need no robot IK; Table 6.1
    counts them for every pose) and add their records to ``out``."""
    if "4.17" in out.records or out.success:
        return
    phi, _ = optimal_grasp_angle(H_o[:3, :3])
    cand = choose_grasp(grasp_candidates(H_o, phi, planner.hand_to_camera),
                        planner.config.grasp_choice)[0]
    sign = "min" if planner.config.sign_417 == "min" else "max"
    gs = planner.grasp_state.solve(cand.transform_hand_to_base[:3, :3], sign)
    out.records["4.17"] = record_of(gs.result, 0.0, gs.reason)
    if out.records["4.17"].success and gs.q_h is not None:
        res, _ = planner.solve_fingers(gs.q_h)
        out.records["4.19"] = record_of(res, 0.0)


def plan_pose(seed: int, q0: np.ndarray, planner: OfflinePlanner,
              printed: OfflinePlanner | None) -> dict:
    """One pose: the printed pass (if any), the single pass and, if that failed and the
    variant has a retry loop, the plan with retries. Returns the row."""
    H = random_object_pose(seed)
    row: dict = {"seed": seed, "pose": pose_parameters(seed)}
    stops = wall_time_stops()
    if printed is not None:
        out_p = printed.plan(H, q0=q0)
        _finger_problems_without_ik(printed, H, out_p)
        row["printed"] = _brief(out_p)
    single = planner.plan(H, q0=q0, one_pass=True)
    out = single
    if not single.success and planner.config.grasp_fallback:
        out = planner.plan(H, q0=q0)
    if not planner.config.reach_select:  # the printed pipeline, as above
        _finger_problems_without_ik(planner, H, single)
    row["single_pass"] = _brief(single)
    row.update(_brief(out))
    row.update({
        "retried": out is not single,
        "phi_g_deg": float(np.degrees(out.phi_g)) if out.success else None,
        "unreachable_grasps": out.unreachable_grasps,
        "T1": out.durations[0], "T3": out.durations[2],
        "margins": ({k: float(v) for k, v in out.verification.margins.items()}
                    if out.verification is not None else None),
        "iterations": {p: r.iterations for p, r in out.records.items()},
        "solve_s": {p: r.solve_time_s for p, r in out.records.items()},
        # IPOPT runs of this pose stopped by max_wall_time: a result of the machine's speed
        "ipopt_wall_time_stops": wall_time_stops() - stops,
    })
    return row


class StudyPlanners:
    """The planners of a study, built on first use and kept (a build takes seconds):
    one per variant; ``printed`` is the printed formulation's (``thesis``)."""

    def __init__(self, default: OfflinePlanner | None = None) -> None:
        self._planners: dict[str, OfflinePlanner] = {}
        if default is not None and default.config == PlannerConfig():
            self._planners["default"] = default

    def get(self, variant: str, max_wall_time: float | None = None) -> OfflinePlanner:
        """The planner of ``variant`` (:data:`VARIANTS`; IPOPT's ``max_wall_time`` [s] if
        given, else the variant's), built if new."""
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
        key = variant if max_wall_time is None else f"{variant}@{max_wall_time:g}s"
        if key not in self._planners:
            self._planners[key] = OfflinePlanner(study_config(variant, max_wall_time))
        return self._planners[key]

    def prepare(self, variant: str, printed: bool, max_wall_time: float | None = None) -> None:
        """Build the planners a study of ``variant`` (and the printed pass) needs."""
        self.get(variant, max_wall_time)
        if printed and variant != "thesis":
            self.get("thesis", max_wall_time)

    def row(self, seed: int, q0_name: str, variant: str, printed: bool,
            max_wall_time: float | None = None) -> dict:
        """:func:`plan_pose` of pose ``seed`` from start state (6.1a) or (6.1b)."""
        q0 = np.asarray(SCENARIO.q0_a if q0_name == "a" else SCENARIO.q0_b)
        printed_planner = (self.get("thesis", max_wall_time) if printed and variant != "thesis"
                           else None)
        return plan_pose(seed, q0, self.get(variant, max_wall_time), printed_planner)


def study_config(variant: str, max_wall_time: float | None = None) -> PlannerConfig:
    """The configuration of ``variant`` with IPOPT's ``max_wall_time`` [s] replaced when
    given (a study on a loaded machine; IPOPT's result is otherwise the same)."""
    cfg = VARIANTS[variant]()
    return cfg if max_wall_time is None else replace(cfg, max_wall_time=float(max_wall_time))
