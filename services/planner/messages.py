"""Conversions between the planner's pure results and the wire messages (schemas.planning)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from common.convert import pose_from_matrix
from models.params import LIMITS
from models.trajectory import Segment
from schemas.planning import GraspInfo, ObservationView, Plan, PlanFailure, SolverStats
from schemas.types import Pose
from services.planner.planner import PROBLEMS, PlanOutcome
from services.planner.solver import SolveResult
from services.planner.viewpoint import View

__all__ = ["failure_plan", "outcome_to_plan", "pose_to_matrix", "solver_stats", "view_message",
           "solver_stats_of"]


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """H_0^o from a ``Pose`` (position, unit quaternion [w, x, y, z])."""
    w, x, y, z = pose.quat_wxyz
    H = np.eye(4)
    H[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    H[:3, 3] = pose.position
    return H


def solver_stats(outcome: PlanOutcome) -> list[SolverStats]:
    """One ``SolverStats`` per problem that ran, in the thesis' order."""
    out = []
    for p in PROBLEMS:
        r = outcome.records.get(p)
        if r is None:
            continue
        obj = r.objective if r.objective is not None and np.isfinite(r.objective) else None
        out.append(SolverStats(problem=p, success=r.success, status=r.status,
                               iterations=int(r.iterations), build_time_s=float(r.build_time_s),
                               solve_time_s=float(r.solve_time_s), objective=obj))
    return out


def solver_stats_of(result: SolveResult, build_time_s: float) -> SolverStats:
    """``SolverStats`` of one IPOPT run."""
    obj = result.objective if np.isfinite(result.objective) else None
    return SolverStats(problem=result.problem, success=result.success, status=result.status,
                       iterations=int(result.iterations), build_time_s=float(build_time_s),
                       solve_time_s=float(result.wall_time_s), objective=obj)


def failure_plan(request_id: str, revision: int, problem: str, reason: str,
                 stats: list[SolverStats] | None = None) -> Plan:
    """A typed failure reply: no segments, ``failure`` set."""
    return Plan(revision=revision, request_id=request_id, segments=[],
                solver_stats=stats or [],
                failure=PlanFailure(problem=problem, reason=reason or "unknown",
                                    solver_stats=stats or []))


def outcome_to_plan(outcome: PlanOutcome, request_id: str, revision: int,
                    t_start: float = 0.0) -> Plan:
    """The plan message: four B-spline segments (4.63) with knots, control points and
    durations, the solver statistics, the grasp and the verification margins.

    Segment start times are absolute sim times: the plan starts at ``t_start`` [s].
    """
    stats = solver_stats(outcome)
    if not outcome.success:
        return failure_plan(request_id, revision, outcome.failed_problem or "?",
                            outcome.reason, stats)
    T1, T2, T3 = outcome.durations
    segs = [
        Segment("approach", t_start, T1, outcome.splines["approach"]).to_message(),
        Segment("grasp", t_start + T1, T2, outcome.splines["grasp"]).to_message(),
        Segment("retreat", t_start + T1 + T2, T3, outcome.splines["retreat"]).to_message(),
        Segment("fingers", t_start + T1, T2, outcome.splines["fingers"]).to_message(),
    ]
    margins = {}
    if outcome.verification is not None:
        margins = {k: float(v) for k, v in outcome.verification.margins.items()
                   if np.isfinite(v)}
    q_G = np.clip(outcome.q_G, LIMITS.q_g_min, LIMITS.q_g_max) if outcome.q_G is not None \
        else np.zeros(4)
    return Plan(revision=revision, request_id=request_id, segments=segs, solver_stats=stats,
                grasp=GraspInfo(phi_g=float(outcome.phi_g), q_G=q_G.tolist()), margins=margins)


def view_message(view: View) -> ObservationView:
    """The wire form of a chosen view (``services.planner.viewpoint.View``)."""
    p = view.params
    finite = np.isfinite(view.translation_std)
    return ObservationView(
        q_goal=view.q.tolist(),
        pose_cam_in_base=pose_from_matrix(view.transform_camera_to_base),
        target_in_base=np.asarray(view.target_in_base).tolist(), source=view.source,
        markers_expected=list(view.markers_seen),
        translation_std=float(view.translation_std) if finite else None,
        rotation_std=float(view.rotation_std) if finite else None,
        covers=view.covers, move_time_bound_s=view.move_time_s,
        distance_m=p["distance_m"], elevation_deg=p["elevation_deg"],
        azimuth_deg=p["azimuth_deg"], roll_deg=p["roll_deg"])
