"""Monte-Carlo study of the offline planner (thesis Sec. 6.3, Table 6.1, Fig. 6.14).

Object poses are drawn exactly as in (6.3) by ``models.grasp_object.random_object_pose``
(pose i uses seed S + i); the robot starts at (6.1a) or (6.1b) and retreats to (6.2).
A problem counts as solved when IPOPT reports ``Solve_Succeeded`` (the thesis' status
bit) in the attempt the planner finally returned; ``all_solved`` needs all six, and
``verified`` additionally the 1 kHz verification of the interpolated plan.

``--one-pass``: every pose is first planned without the retry loop
(``OfflinePlanner.plan(one_pass=True)``: one grasp, one attempt); only a pose that fails
is planned again with the retries. Both rates are reported (``one_pass`` and the rows'
``one_pass_*`` fields beside the default figures, which are then after retries).

    python -m bench.offline_planning --n 1000 --seed 0 --q0 a --json bench/results/offline_a.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from models.grasp_object import random_object_pose
from models.params import SCENARIO
from services.planner.config import PlannerConfig
from services.planner.planner import PROBLEMS, OfflinePlanner

THESIS_TABLE_6_1 = {"4.7": (20000, 100.0), "4.17": (19598, 98.0), "4.19": (20000, 100.0),
                    "4.30": (13440, 67.2), "4.44": (18780, 93.9), "4.46": (15845, 79.2)}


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


def _progress(i: int, n: int, ok: int, t0: float) -> None:
    width = 30
    done = int(width * i / n)
    rate = i / max(time.perf_counter() - t0, 1e-9)
    eta = (n - i) / rate if rate > 0 else 0.0
    sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{n} ok {ok} "
                     f"{rate:.2f}/s eta {eta:.0f} s ")
    sys.stderr.flush()


def scatter_matrix(rows: list[dict], path: Path) -> None:
    """Fig. 6.14 style: pairwise scatter of the pose draws, red all solved, blue not."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ["x", "y", "z", "alpha_deg", "beta_deg", "gamma_deg"]
    data = np.array([[r["pose"][k] for k in keys] for r in rows])
    ok = np.array([r["all_solved"] for r in rows])
    n = len(keys)
    fig, axes = plt.subplots(n, n, figsize=(12, 12))
    for i in range(n):
        for j in range(n):
            ax = axes[i, j]
            if i == j:
                ax.hist([data[ok, i], data[~ok, i]], bins=20, color=["red", "blue"], stacked=True)
            else:
                ax.scatter(data[ok, j], data[ok, i], s=2, c="red", label="all solved")
                ax.scatter(data[~ok, j], data[~ok, i], s=6, c="blue", label="some failed")
            if i == n - 1:
                ax.set_xlabel(keys[j])
            if j == 0:
                ax.set_ylabel(keys[i])
    fig.suptitle(f"Offline planning Monte Carlo: {ok.sum()}/{len(ok)} all solved "
                 "(red), some failed (blue)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def run(n: int, seed: int, q0_name: str, config: PlannerConfig, one_pass: bool = False) -> dict:
    q0 = np.asarray(SCENARIO.q0_a if q0_name == "a" else SCENARIO.q0_b)
    t_build = time.perf_counter()
    planner = OfflinePlanner(config)
    build_s = time.perf_counter() - t_build
    rows = []
    t0 = time.perf_counter()
    ok_count = 0
    first: dict[str, object] = {}
    for i in range(n):
        s = seed + i
        if one_pass:
            out = planner.plan(random_object_pose(s), q0=q0, one_pass=True)
            first = {"one_pass_verified": bool(out.success),
                     "one_pass_failed_problem": out.failed_problem,
                     "one_pass_reason": out.reason[:200], "one_pass_wall_s": out.wall_time_s,
                     "one_pass_solved": {p: bool(p in out.records and out.records[p].success)
                                         for p in PROBLEMS}}
            if not out.success:
                out = planner.plan(random_object_pose(s), q0=q0)
        else:
            out = planner.plan(random_object_pose(s), q0=q0)
        solved = {p: bool(p in out.records and out.records[p].success) for p in PROBLEMS}
        all_solved = all(solved.values())
        ok_count += int(out.success)
        rows.append({
            "seed": s, "pose": pose_parameters(s), "solved": solved, "all_solved": all_solved,
            "verified": bool(out.success), "failed_problem": out.failed_problem,
            "reason": out.reason[:200], "wall_s": out.wall_time_s, "attempts": out.attempts,
            "phi_g_deg": float(np.degrees(out.phi_g)) if out.success else None,
            "unreachable_grasps": out.unreachable_grasps, **first,
            "T1": out.durations[0], "T3": out.durations[2],
            "margins": ({k: float(v) for k, v in out.verification.margins.items()}
                        if out.verification is not None else None),
            "iterations": {p: r.iterations for p, r in out.records.items()},
            "solve_s": {p: r.solve_time_s for p, r in out.records.items()},
        })
        _progress(i + 1, n, ok_count, t0)
    sys.stderr.write("\n")
    walls = np.array([r["wall_s"] for r in rows])
    problems = {}
    for p in PROBLEMS:
        k = sum(r["solved"][p] for r in rows)
        problems[p] = {"solved": k, "rate": k / n}
    margins = [r["margins"] for r in rows if r["margins"] and r["verified"]]
    worst = ({k: min(m[k] for m in margins) for k in margins[0]} if margins else {})
    fails: dict[str, int] = {}
    for r in rows:
        if not r["verified"]:
            fails[str(r["failed_problem"])] = fails.get(str(r["failed_problem"]), 0) + 1
    summary_one_pass = None
    if one_pass:
        fails1: dict[str, int] = {}
        for r in rows:
            if not r["one_pass_verified"]:
                key = str(r["one_pass_failed_problem"])
                fails1[key] = fails1.get(key, 0) + 1
        summary_one_pass = {
            "verified_rate": sum(r["one_pass_verified"] for r in rows) / n,
            "verified": sum(r["one_pass_verified"] for r in rows),
            "problems": {p: sum(r["one_pass_solved"][p] for r in rows) for p in PROBLEMS},
            "failures_by_problem": fails1,
            "wall_s": _quantiles([r["one_pass_wall_s"] for r in rows]),
            "retried": sum(not r["one_pass_verified"] for r in rows),
        }
    return {
        "n": n, "seed": seed, "q0": q0_name, "one_pass": summary_one_pass,
        "machine_note": "2 cores, shared with other "
        "processes; wall times are wall clock of the whole plan incl. verification",
        "config": {k: (list(v) if isinstance(v, tuple) else v)
                                                        for k, v in vars(config).items()},
        "problems": problems,
        "all_solved_rate": sum(r["all_solved"] for r in rows) / n,
        "verified_rate": sum(r["verified"] for r in rows) / n,
        "plan_wall_s": {"median": float(np.median(walls)), "p95": float(np.percentile(walls, 95)),
                        "max": float(walls.max()), "mean": float(walls.mean())},
        "solver_build_s": build_s,
        "failures_by_problem": fails,
        "worst_verified_margins": worst,
        "attempts_mean": float(np.mean([r["attempts"] for r in rows])),
        "rows": rows,
    }


def _quantiles(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "mean": float(a.mean())}


def print_table(result: dict) -> None:
    print(f"\nOffline planning, n = {result['n']}, seed {result['seed']}, q0 ({result['q0']})")
    print(f"{'problem':>8} | {'thesis solved':>13} {'thesis rate':>11} | {'ours solved':>11} "
          f"{'ours rate':>9}")
    for p in PROBLEMS:
        ts, tr = THESIS_TABLE_6_1[p]
        ours = result["problems"][p]
        print(f"{'(' + p + ')':>8} | {ts:>13d} {tr:>10.1f}% | {ours['solved']:>11d} "
              f"{100 * ours['rate']:>8.1f}%")
    print(f"all six solved: {100 * result['all_solved_rate']:.1f} %   verified plans: "
          f"{100 * result['verified_rate']:.1f} %")
    w = result["plan_wall_s"]
    print(f"plan wall time [s]: median {w['median']:.3f}  p95 {w['p95']:.3f}  max {w['max']:.3f}")
    if result["failures_by_problem"]:
        print(f"failures by problem: {result['failures_by_problem']}")
    o = result.get("one_pass")
    if o:
        print(f"one pass (no retries): {o['verified']}/{result['n']} verified "
              f"({100 * o['verified_rate']:.1f} %), failures {o['failures_by_problem']}; "
              f"the figures above are after retries of the {o['retried']} that failed; "
              f"one-pass wall [s] median {o['wall_s']['median']:.3f} p95 {o['wall_s']['p95']:.3f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q0", choices=("a", "b"), default="a")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None, help="scatter matrix (default: beside json)")
    ap.add_argument("--variant", choices=("default", "thesis", "thesis-robot"),
                    default="default",
                    help="thesis: every problem as printed; thesis-robot: robot problems "
                         "and pipeline as printed, finger fixes kept")
    ap.add_argument("--one-pass", action="store_true",
                    help="plan each pose once without the retry loop first; retry only the "
                         "failures; report both rates")
    args = ap.parse_args(argv)
    cfg = {"default": PlannerConfig, "thesis": PlannerConfig.thesis,
           "thesis-robot": PlannerConfig.thesis_robot}[args.variant]()
    result = run(args.n, args.seed, args.q0, cfg, one_pass=args.one_pass)
    print_table(result)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
        png = args.png or args.json.with_suffix(".png")
        scatter_matrix(result["rows"][:10000], png)
        print(f"wrote {args.json} and {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
