"""Monte-Carlo study of the offline planner (thesis Sec. 6.3, Table 6.1, Fig. 6.14).

Object poses are drawn exactly as in (6.3) by ``models.grasp_object.random_object_pose``
(pose i uses seed S + i); the robot starts at (6.1a) or (6.1b) and retreats to (6.2).
A problem counts as solved when IPOPT reports ``Solve_Succeeded`` (the thesis' status
bit); ``all_solved`` needs all six, and ``verified`` additionally the 1 kHz verification
of the interpolated plan.

Every pose is planned three ways, reported side by side (issue 16):

- the printed formulation (``PlannerConfig.thesis``), one pass, as in Table 6.1; where
  its grasp pose (4.10) has no IK solution, (4.17) and (4.19) (which need no robot IK)
  are still solved, so that their rates count every pose as the thesis' do (so for
  every variant without the reachable grasp selection);
- the variant under study (``--variant``, default: our default), in a single pass
  (``OfflinePlanner.plan(one_pass=True)``: one grasp, one attempt);
- the same variant with its retry loop, run only for the poses whose single pass failed.

The JSON keeps ``problems.<k>.rate`` and ``all_solved_rate`` (the variant after retries)
and adds ``problems.<k>.single_pass_rate``, ``all_solved_single_pass_rate`` and the
``printed`` block; every failure carries its cause (IK, IPOPT status, verification).

    python -m bench.offline_planning --n 100 --seed 0 --q0 a --json bench/results/offline_a.json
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
from services.planner.grasp import choose_grasp, grasp_candidates, optimal_grasp_angle
from services.planner.outcome import PlanOutcome, record_of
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
    })
    return row


def _counts(values: list[str | None]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        if v is not None:
            out[v] = out.get(v, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def summarise(rows: list[dict]) -> dict:
    """Rates per problem of the three runs of ``plan_pose`` and the causes of failure."""
    n = len(rows)
    problems = {}
    for p in PROBLEMS:
        k = sum(r["solved"][p] for r in rows)
        k1 = sum(r["single_pass"]["solved"][p] for r in rows)
        problems[p] = {"solved": k, "rate": k / n,
                       "single_pass_solved": k1, "single_pass_rate": k1 / n}
    out = {
        "problems": problems,
        "all_solved_rate": sum(r["all_solved"] for r in rows) / n,
        "all_solved_single_pass_rate": sum(r["single_pass"]["all_solved"] for r in rows) / n,
        "verified_rate": sum(r["verified"] for r in rows) / n,
        "verified_single_pass_rate": sum(r["single_pass"]["verified"] for r in rows) / n,
        "retried": sum(r["retried"] for r in rows),
        "causes": {"single_pass": _counts([r["single_pass"]["cause"] for r in rows]),
                   "after_retries": _counts([r["cause"] for r in rows])},
        "failures_by_problem": _counts([str(r["failed_problem"]) for r in rows
                                        if not r["verified"]]),
        "printed": None,
    }
    if rows and "printed" in rows[0]:
        pr = [r["printed"] for r in rows]
        out["printed"] = {
            "problems": {p: {"solved": sum(x["solved"][p] for x in pr),
                             "rate": sum(x["solved"][p] for x in pr) / n} for p in PROBLEMS},
            "all_solved_rate": sum(x["all_solved"] for x in pr) / n,
            "verified_rate": sum(x["verified"] for x in pr) / n,
            "causes": _counts([x["cause"] for x in pr]),
        }
    return out


def _config_json(config: PlannerConfig) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(config).items()}


def run(n: int, seed: int, q0_name: str, config: PlannerConfig,
        printed: PlannerConfig | None = None) -> dict:
    """Plan n poses (seeds seed .. seed + n - 1) with ``config`` (single pass, then
    retries) and, when given, with the printed formulation ``printed``."""
    q0 = np.asarray(SCENARIO.q0_a if q0_name == "a" else SCENARIO.q0_b)
    t_build = time.perf_counter()
    planner = OfflinePlanner(config)
    printed_planner = OfflinePlanner(printed) if printed is not None else None
    build_s = time.perf_counter() - t_build
    rows = []
    t0 = time.perf_counter()
    ok_count = 0
    for i in range(n):
        rows.append(plan_pose(seed + i, q0, planner, printed_planner))
        ok_count += int(rows[-1]["verified"])
        _progress(i + 1, n, ok_count, t0)
    sys.stderr.write("\n")
    walls = np.array([r["wall_s"] for r in rows])
    margins = [r["margins"] for r in rows if r["margins"] and r["verified"]]
    worst = ({k: min(m[k] for m in margins) for k in margins[0]} if margins else {})
    summary = summarise(rows)
    if summary["printed"] is not None and printed is not None:
        summary["printed"]["config"] = _config_json(printed)
    return {
        "n": n, "seed": seed, "q0": q0_name,
        "machine_note": "2 cores, shared with other "
        "processes; wall times are wall clock of the whole plan incl. verification",
        "config": _config_json(config),
        **summary,
        "plan_wall_s": _quantiles(walls.tolist()),
        "single_pass_wall_s": _quantiles([r["single_pass"]["wall_s"] for r in rows]),
        "solver_build_s": build_s,
        "worst_verified_margins": worst,
        "attempts_mean": float(np.mean([r["attempts"] for r in rows])),
        "rows": rows,
    }


def _quantiles(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "mean": float(a.mean())}


def print_table(result: dict, variant: str = "default") -> None:
    n = result["n"]
    print(f"\nOffline planning, n = {n}, seed {result['seed']}, q0 ({result['q0']}); "
          "solved = IPOPT Solve_Succeeded")
    cols: list[tuple[str, dict, str]] = []
    pr = result.get("printed")
    if pr:
        cols.append(("printed, 1 pass", {p: v["rate"] for p, v in pr["problems"].items()},
                     "all_solved_rate"))
    cols.append((f"{variant}, 1 pass",
                 {p: v["single_pass_rate"] for p, v in result["problems"].items()},
                 "all_solved_single_pass_rate"))
    cols.append((f"{variant}, retries", {p: v["rate"] for p, v in result["problems"].items()},
                 "all_solved_rate"))
    head = f"{'problem':>10} | {'thesis (n = 20000)':>18}"
    print(head + "".join(f" | {c[0]:>18}" for c in cols))
    for p in PROBLEMS:
        line = f"{'(' + p + ')':>10} | {THESIS_TABLE_6_1[p][1]:>17.1f}%"
        print(line + "".join(f" | {100 * c[1][p]:>17.1f}%" for c in cols))
    alls = [pr["all_solved_rate"]] if pr else []
    alls += [result["all_solved_single_pass_rate"], result["all_solved_rate"]]
    print(f"{'all six':>10} | {'':>18}" + "".join(f" | {100 * a:>17.1f}%" for a in alls))
    ver = [pr["verified_rate"]] if pr else []
    ver += [result["verified_single_pass_rate"], result["verified_rate"]]
    print(f"{'verified':>10} | {'':>18}" + "".join(f" | {100 * v:>17.1f}%" for v in ver))
    if pr:
        print(f"causes, printed: {pr['causes']}")
    print(f"causes, {variant} single pass: {result['causes']['single_pass']}")
    print(f"causes, {variant} after retries ({result['retried']} retried): "
          f"{result['causes']['after_retries']}")
    w = result["plan_wall_s"]
    print(f"plan wall time [s]: median {w['median']:.3f}  p95 {w['p95']:.3f}  max {w['max']:.3f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q0", choices=("a", "b"), default="a")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None, help="scatter matrix (default: beside json)")
    ap.add_argument("--variant", choices=("default", "thesis", "thesis-literal", "thesis-robot"),
                    default="default",
                    help="thesis: every problem as printed, in the feasible reading of "
                         "(4.17)-(4.19) (docs/models.md); thesis-literal: every symbol as "
                         "printed ((4.19) infeasible); thesis-robot: robot problems and "
                         "pipeline as printed, our finger fixes and margins kept")
    ap.add_argument("--one-pass", action="store_true",
                    help="kept for old command lines: the single pass is always measured")
    ap.add_argument("--no-printed", action="store_true",
                    help="skip the printed formulation's column (half the run time)")
    args = ap.parse_args(argv)
    cfg = {"default": PlannerConfig, "thesis": PlannerConfig.thesis,
           "thesis-literal": PlannerConfig.thesis_literal,
           "thesis-robot": PlannerConfig.thesis_robot}[args.variant]()
    printed = None if args.no_printed or args.variant == "thesis" else PlannerConfig.thesis()
    result = run(args.n, args.seed, args.q0, cfg, printed)
    print_table(result, args.variant)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
        png = args.png or args.json.with_suffix(".png")
        scatter_matrix(result["rows"][:10000], png)
        print(f"wrote {args.json} and {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
