"""What one plan request produced: per-problem records and the outcome (pure data)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.planner.solver import SolveResult

__all__ = ["PlanOutcome", "ProblemRecord", "record_of"]


@dataclass
class ProblemRecord:
    """One problem's outcome in a planning attempt."""

    problem: str
    success: bool
    status: str
    iterations: int = 0
    solve_time_s: float = 0.0
    build_time_s: float = 0.0
    objective: float | None = None
    reason: str = ""


@dataclass
class PlanOutcome:
    """Everything one plan request produced (pure data; the node turns it into messages)."""

    success: bool
    records: dict[str, ProblemRecord]
    failed_problem: str | None = None
    reason: str = ""
    phi_g: float = float("nan")
    flipped: bool = False
    q_G: np.ndarray | None = None
    durations: tuple[float, float, float] = (0.0, 0.0, 0.0)
    nodes: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # seg -> q, qd, u
    splines: dict[str, object] = field(default_factory=dict)
    verification: object | None = None
    attempts: int = 0  # passes (4.17) -> (4.46) run (a grasp skipped as unreachable: none)
    unreachable_grasps: int = 0  # (phi_g, g / g~) skipped: (4.10) or (4.24) out of reach
    wall_time_s: float = 0.0
    object_pose: np.ndarray | None = None  # H_0^o at the grasp time
    object_velocity: np.ndarray | None = None  # [m/s] v_o of a moving target, else None
    grasp_point: np.ndarray | None = None
    rotation_grasp: np.ndarray | None = None


def record_of(res: SolveResult, build: float, reason: str = "") -> ProblemRecord:
    """The record of one solver run (a non-empty ``reason`` marks it failed)."""
    ok = res.success and not reason
    why = reason or ("" if res.success else f"IPOPT: {res.status}")
    return ProblemRecord(res.problem, ok, res.status, res.iterations, res.wall_time_s, build,
                         res.objective, why)
