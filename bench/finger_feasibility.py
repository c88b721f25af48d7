"""Why the printed finger problem (4.19) is infeasible, and which readings make it solve.

For each object pose of (6.3) (seed S + i) the printed pipeline's grasp is taken: the
(4.7) optimum, the (4.13) candidate, (4.17) with the "max" sign and without a reach
bound. Its end state q_h,T2* is then put into variants of (4.19), all with the printed
bounds of Table A.8 (no margins) and N_G + 1 nodes over T2:

- ``exact``: (4.19) as printed (effort cost, (4.19c) exact, rest to rest);
- ``acc_scale``: the smallest factor s on the acceleration bound (4.19f) at which the
  exact (4.19c) is feasible (min s); ``acc_vel_scale`` the same with (4.19e) also x s;
- ``y_tol``: the smallest |y_G,k - linear_k| [m] at the printed bounds (min tol);
- ``free_end_velocity``: (4.19d) on the positions only;
- ``rad_units``: the bounds' numbers read as rad/s, rad/s^2 (x 180/pi);
- ``grid_reach_y_tol``: min tol when (4.17) ends within the grid reach
  (``PlannerConfig.thesis``).

    python -m bench.finger_feasibility --n 6 --seed 0 --n-grasp 2,4,10,20 --json out.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import casadi as ca
import numpy as np

from models.grasp_object import random_object_pose
from models.hand import joints_to_grasp, joints_to_grasp_casadi
from models.params import HAND, LIMITS, SCENARIO
from services.planner.finger_reach import grid_reach, linear_travel_bound
from services.planner.grasp import (
    GraspStateProblem,
    choose_grasp,
    finger_reach,
    grasp_candidates,
    optimal_grasp_angle,
    transform_hand_to_camera,
)

MOVING = [1, 2, 5, 6]  # q_h2, q_h3, q_h6, q_h7
OPTS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
        "ipopt.max_iter": 1000}


def _probe(q_end: np.ndarray, n_grasp: int, goal: str, free_end_velocity: bool = False,
           bound_scale: float = 1.0, scale_velocity: bool = False,
           ) -> tuple[bool, str, float, np.ndarray]:
    """One variant of (4.19) from [q_h,0, 0] to [q_end, 0] in T2.

    ``goal``: "effort" (printed cost, (4.19c) exact), "min_scale" (min s, |u| <= s a,
    and |qd| <= s v when ``scale_velocity``), "min_tol" (min t, |y_G - linear| <= t).
    Returns (solved, IPOPT status, s or t, U (7, N_G + 1) [rad/s^2]).
    """
    q0 = np.asarray(HAND.q_h0, dtype=float)
    a = np.asarray(LIMITS.qdd_h_max) * bound_scale
    v = np.asarray(LIMITS.qd_h_max) * bound_scale
    n = n_grasp + 1
    dt = SCENARIO.t2 / n_grasp
    X, U, s = ca.SX.sym("X", 14, n), ca.SX.sym("U", 7, n), ca.SX.sym("s")
    g, lo, hi = [], [], []

    def add(expr: ca.SX, lower: float, upper: float) -> None:
        expr = ca.vec(expr)
        g.append(expr)
        lo.extend([lower] * expr.numel())
        hi.extend([upper] * expr.numel())

    F = ca.vertcat(X[7:, :], U)
    add(X[:, 1:] - X[:, :-1] - 0.5 * dt * (F[:, :-1] + F[:, 1:]), 0.0, 0.0)  # (4.19b)
    y0, y1 = joints_to_grasp(q0)[2], joints_to_grasp(q_end)[2]
    for k in range(1, n - 1):  # (4.19c)
        dev = joints_to_grasp_casadi(X[:7, k])[2] - (y0 + k / n_grasp * (y1 - y0))
        if goal == "min_tol":
            add(dev - s, -np.inf, 0.0)
            add(dev + s, 0.0, np.inf)
        else:
            add(dev, 0.0, 0.0)
    if goal == "min_scale":
        for k in range(n):
            add(U[:, k] - s * a, -np.inf, 0.0)
            add(U[:, k] + s * a, 0.0, np.inf)
            if scale_velocity:
                add(X[7:, k] - s * v, -np.inf, 0.0)
                add(X[7:, k] + s * v, 0.0, np.inf)
    w = ca.vertcat(ca.vec(X), ca.vec(U), s)
    lbx, ubx = np.full(w.numel(), -np.inf), np.full(w.numel(), np.inf)
    xi = np.arange(14 * n).reshape(n, 14).T
    ui = 14 * n + np.arange(7 * n).reshape(n, 7).T
    lbx[xi[:7]] = np.asarray(LIMITS.q_h_min)[:, None]
    ubx[xi[:7]] = np.asarray(LIMITS.q_h_max)[:, None]
    if not (goal == "min_scale" and scale_velocity):
        lbx[xi[7:]], ubx[xi[7:]] = -v[:, None], v[:, None]
    if goal != "min_scale":
        lbx[ui], ubx[ui] = -a[:, None], a[:, None]
    lbx[xi[:7, 0]] = ubx[xi[:7, 0]] = q0  # (4.19d)
    lbx[xi[:7, -1]] = ubx[xi[:7, -1]] = q_end
    if not free_end_velocity:
        lbx[xi[7:, [0, -1]]] = ubx[xi[7:, [0, -1]]] = 0.0
    lbx[-1] = 0.0
    if goal == "effort":
        ubx[-1] = 0.0
        f = dt * ca.sumsqr(U[:, 1:])  # (4.19a), k = 1..N_G
    else:
        f = s
    solver = ca.nlpsol("probe", "ipopt", {"x": w, "f": f, "g": ca.vertcat(*g)}, OPTS)
    tau = np.linspace(0.0, 1.0, n)
    q_guess = q0[:, None] + (q_end - q0)[:, None] * (3 * tau**2 - 2 * tau**3)
    w0 = np.concatenate([np.vstack([q_guess, np.zeros((7, n))]).T.ravel(), np.zeros(7 * n),
                         [0.0 if goal == "effort" else 1.0]])
    sol = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lo, ubg=hi)
    status = str(solver.stats()["return_status"])
    x = np.asarray(sol["x"]).ravel()
    return status == "Solve_Succeeded", status, float(x[-1]), x[ui]


def y_acceleration_capacity(q_h: np.ndarray) -> float:
    """a_y = sum_i |dy_G/dq_hi| a_i over the moving joints at q_h [m/s^2] (first-order
    capacity of y_G, the a_y of ``linear_travel_bound``)."""
    q = ca.SX.sym("q", 7)
    jac = ca.Function("J", [q], [ca.jacobian(joints_to_grasp_casadi(q)[2], q)])
    J = np.asarray(jac(q_h)).ravel()
    return float(np.sum(np.abs(J[MOVING]) * np.asarray(LIMITS.qdd_h_max)[MOVING]))


def printed_grasp_end(seed: int, states: GraspStateProblem, hand_to_camera: np.ndarray
                      ) -> tuple[bool, np.ndarray]:
    """(4.7) -> (4.13) -> (4.17) "max" as in the printed pipeline: (solved, q_h,T2*)."""
    H = random_object_pose(seed)
    phi, _ = optimal_grasp_angle(H[:3, :3])
    cand = choose_grasp(grasp_candidates(H, phi, hand_to_camera), "norm")[0]
    res = states.solve(cand.transform_hand_to_base[:3, :3], "max")
    return res.success, res.q_h


def run(n: int, seed: int, grids: list[int]) -> dict:
    hand_to_camera = transform_hand_to_camera()
    q0 = np.asarray(HAND.q_h0, dtype=float)
    free = GraspStateProblem()
    n_ref = 10
    bounded = GraspStateProblem(reach=finger_reach(1.0, SCENARIO.t2, n_ref))
    reach = {N: float(np.degrees(grid_reach(LIMITS.qdd_h_max[1], LIMITS.qd_h_max[1],
                                            SCENARIO.t2, N))) for N in grids}
    rows = []
    for i in range(n):
        s = seed + i
        ok, q_end = printed_grasp_end(s, free, hand_to_camera)
        dy = float(joints_to_grasp(q_end)[2] - joints_to_grasp(q0)[2])
        a_y = y_acceleration_capacity(0.5 * (q0 + q_end))
        row: dict = {"seed": s, "4.17_solved": ok, "dy_G_mm": 1e3 * dy,
                     "stroke_deg": np.degrees(np.abs(q_end - q0)[MOVING]).round(2).tolist(),
                     "a_y": a_y, "grids": {}}
        for N in grids:
            exact = _probe(q_end, N, "effort")
            acc = _probe(q_end, N, "min_scale")
            accv = _probe(q_end, N, "min_scale", scale_velocity=True)
            tol = _probe(q_end, N, "min_tol")
            row["grids"][str(N)] = {
                "exact": exact[0], "exact_status": exact[1],
                "acc_scale": acc[2] if acc[0] else None,
                "acc_vel_scale": accv[2] if accv[0] else None,
                "y_tol_mm": 1e3 * tol[2] if tol[0] else None,
                "linear_travel_bound_mm": 1e3 * linear_travel_bound(a_y, SCENARIO.t2, N),
            }
        free_v = _probe(q_end, n_ref, "effort", free_end_velocity=True)
        rad = _probe(q_end, n_ref, "effort", bound_scale=180.0 / np.pi)
        ok_b, q_end_b = printed_grasp_end(s, bounded, hand_to_camera)
        tol_b = _probe(q_end_b, n_ref, "min_tol")
        a = np.asarray(LIMITS.qdd_h_max)[:, None]
        row.update({
            "free_end_velocity": free_v[0],
            "rad_units": rad[0],
            "rad_units_max_acc_ratio": float(np.max(np.abs(rad[3]) / a)) if rad[0] else None,
            "grid_reach_4.17_solved": ok_b,
            "grid_reach_dy_G_mm": 1e3 * float(joints_to_grasp(q_end_b)[2]
                                             - joints_to_grasp(q0)[2]),
            "grid_reach_y_tol_mm": 1e3 * tol_b[2] if tol_b[0] else None,
        })
        rows.append(row)
        print(_row_line(row), flush=True)
    return {"n": n, "seed": seed, "grids": grids, "reference_grid": n_ref,
            "grid_reach_proximal_deg": reach, "rows": rows, "summary": summarise(rows, grids)}


def _row_line(r: dict) -> str:
    g = " ".join(f"N{N}: exact {v['exact']:d} s {v['acc_scale'] or float('nan'):.1f} "
                 f"tol {v['y_tol_mm'] or float('nan'):.2f}" for N, v in r["grids"].items())
    return (f"seed {r['seed']}: dy_G {r['dy_G_mm']:.1f} mm, strokes {r['stroke_deg']} deg | "
            f"{g} | free v {r['free_end_velocity']:d} rad {r['rad_units']:d} | "
            f"reach-bounded tol {r['grid_reach_y_tol_mm'] or float('nan'):.2f} mm")


def _span(values: list[float | None]) -> list[float] | None:
    got = [v for v in values if v is not None]
    return [float(min(got)), float(max(got))] if got else None


def summarise(rows: list[dict], grids: list[int]) -> dict:
    """Counts and [min, max] of every variant over the poses."""
    out: dict = {"n": len(rows), "dy_G_mm": _span([abs(r["dy_G_mm"]) for r in rows]),
                 "max_proximal_stroke_deg": _span([max(r["stroke_deg"][0], r["stroke_deg"][2])
                                                   for r in rows]),
                 "grids": {}}
    for N in grids:
        g = [r["grids"][str(N)] for r in rows]
        out["grids"][str(N)] = {
            "exact_solved": sum(v["exact"] for v in g),
            "acc_scale": _span([v["acc_scale"] for v in g]),
            "acc_vel_scale": _span([v["acc_vel_scale"] for v in g]),
            "y_tol_mm": _span([v["y_tol_mm"] for v in g]),
            "y_tol_feasible": sum(v["y_tol_mm"] is not None for v in g),
            "linear_travel_bound_mm": _span([v["linear_travel_bound_mm"] for v in g]),
        }
    out["free_end_velocity_solved"] = sum(r["free_end_velocity"] for r in rows)
    out["rad_units_solved"] = sum(r["rad_units"] for r in rows)
    out["rad_units_max_acc_ratio"] = _span([r["rad_units_max_acc_ratio"] for r in rows])
    out["grid_reach_y_tol_mm"] = _span([r["grid_reach_y_tol_mm"] for r in rows])
    out["grid_reach_y_tol_feasible"] = sum(r["grid_reach_y_tol_mm"] is not None for r in rows)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-grasp", default="2,4,10,20", help="N_G values, comma separated")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    result = run(args.n, args.seed, [int(x) for x in args.n_grasp.split(",")])
    print(json.dumps(result["summary"], indent=1))
    print("grid reach of q_h2 / q_h6 [deg] by N_G:", result["grid_reach_proximal_deg"])
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
