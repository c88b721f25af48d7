"""Build and solve separated: a pure NLP description, and a solver object built once.

``NlpProblem`` is what a builder returns (symbols, cost, constraints, default bounds);
it never runs IPOPT. ``NlpSolver`` wraps ``casadi.nlpsol('ipopt')`` (MUMPS), built once
per problem shape with the pose as a parameter, and returns a ``SolveResult`` with the
status, iteration count and wall time of each solve (construction is the expensive
part, so it is done once and reused; docs/benchmarks.md: one-time build 6.0 s).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["NlpProblem", "NlpSolver", "SolveResult", "SUCCESS_STATUSES"]

#: IPOPT statuses counted as "solved" (the thesis' status bit: an optimal solution).
SUCCESS_STATUSES = frozenset({"Solve_Succeeded"})


@dataclass
class NlpProblem:
    """min f(w, p) s.t. lbg <= g(w, p) <= ubg, lbx <= w <= ubx (pure data).

    ``layout`` maps a name to the index array of that block in w (e.g. "q" -> (7, N+1)).
    """

    name: str  # thesis number, e.g. "4.30"
    w: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    lbg: np.ndarray
    ubg: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    layout: dict[str, np.ndarray] = field(default_factory=dict)
    g_names: list[tuple[str, int, int]] = field(default_factory=list)  # (name, start, stop)

    @property
    def n_w(self) -> int:
        return int(self.w.numel())

    @property
    def n_g(self) -> int:
        return int(self.g.numel())

    def block(self, w: np.ndarray, name: str) -> np.ndarray:
        """The entries of block ``name`` of a solution vector, shaped like the layout."""
        idx = self.layout[name]
        return np.asarray(w, dtype=float).ravel()[idx.ravel()].reshape(idx.shape)


@dataclass
class SolveResult:
    """What one IPOPT run returned."""

    problem: str
    success: bool
    status: str
    iterations: int
    wall_time_s: float
    objective: float
    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    max_violation: float  # max bound / constraint violation of the returned point

    def block(self, nlp: NlpProblem, name: str) -> np.ndarray:
        return nlp.block(self.w, name)


#: IPOPT's return status when its max_wall_time ran out
WALL_TIME_STATUS = "Maximum_WallTime_Exceeded"
_STOPS = threading.local()


def wall_time_stops() -> int:
    """How many IPOPT runs of the calling thread stopped at ``max_wall_time`` (a result
    that depends on the machine's speed; the planner node counts the replies they
    shaped, issue 19)."""
    return getattr(_STOPS, "n", 0)


class NlpSolver:
    """IPOPT (MUMPS) for one ``NlpProblem``; build once, solve many times."""

    def __init__(self, nlp: NlpProblem, ipopt: dict[str, Any] | None = None,
                 expand: bool = True) -> None:
        t0 = time.perf_counter()
        self.nlp = nlp
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "ipopt.linear_solver": "mumps",
            "ipopt.sb": "yes",
            "print_time": False,
            "expand": expand,
            "error_on_fail": False,
        }
        for key, value in (ipopt or {}).items():
            opts[key if "." in key else f"ipopt.{key}"] = value
        self._solver = ca.nlpsol(f"nlp_{nlp.name.replace('.', '_')}", "ipopt",
                                 {"x": nlp.w, "p": nlp.p, "f": nlp.f, "g": nlp.g}, opts)
        self._g_fun = ca.Function("g", [nlp.w, nlp.p], [nlp.g])
        self.build_time_s = time.perf_counter() - t0

    def solve(self, p: np.ndarray, w0: np.ndarray, lbx: np.ndarray | None = None,
              ubx: np.ndarray | None = None, lam_g0: np.ndarray | None = None,
              lam_x0: np.ndarray | None = None, lbg: np.ndarray | None = None,
              ubg: np.ndarray | None = None) -> SolveResult:
        """Solve with parameter ``p`` from ``w0``; bounds (of w and of g) default to the
        problem's."""
        nlp = self.nlp
        lbx = nlp.lbx if lbx is None else lbx
        ubx = nlp.ubx if ubx is None else ubx
        lbg = nlp.lbg if lbg is None else lbg
        ubg = nlp.ubg if ubg is None else ubg
        w0 = np.clip(np.asarray(w0, dtype=float).ravel(), lbx, ubx)
        args: dict[str, Any] = {"x0": w0, "p": p, "lbx": lbx, "ubx": ubx,
                                "lbg": lbg, "ubg": ubg}
        if lam_g0 is not None:
            args["lam_g0"] = lam_g0
        if lam_x0 is not None:
            args["lam_x0"] = lam_x0
        t0 = time.perf_counter()
        sol = self._solver(**args)
        wall = time.perf_counter() - t0
        stats = self._solver.stats()
        status = str(stats.get("return_status", "unknown"))
        if status == WALL_TIME_STATUS:
            _STOPS.n = wall_time_stops() + 1
        w = np.asarray(sol["x"]).ravel()
        g = np.asarray(self._g_fun(w, p)).ravel()
        viol = max(
            float(np.max(np.maximum(lbg - g, 0.0), initial=0.0)),
            float(np.max(np.maximum(g - ubg, 0.0), initial=0.0)),
            float(np.max(np.maximum(lbx - w, 0.0), initial=0.0)),
            float(np.max(np.maximum(w - ubx, 0.0), initial=0.0)),
        )
        if not np.all(np.isfinite(w)):
            viol = float("inf")
        return SolveResult(
            problem=nlp.name, success=status in SUCCESS_STATUSES, status=status,
            iterations=int(stats.get("iter_count", 0)), wall_time_s=wall,
            objective=float(sol["f"]), w=w, lam_g=np.asarray(sol["lam_g"]).ravel(),
            lam_x=np.asarray(sol["lam_x"]).ravel(), max_violation=viol,
        )
