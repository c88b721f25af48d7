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

``--workers N`` has a pool of N planner services answer the poses over Zenoh
(``bench.planner_pool``: the same service launch.py runs, each pose a
``planner/study_request``), with a progress bar of rate and ETA. Either way each pose's
row is appended to ``--rows`` (default: beside ``--json``, ``.rows.jsonl``) as it comes,
and ``--resume`` continues an interrupted run: only the poses not in it are planned (a
file of another study or commit is refused). The report gives ``workers``,
``poses_this_run``, ``seeds_failed`` and ``throughput_poses_per_s`` (after every worker
built its planners; ``startup_s`` before).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench.e2e import source_revision
from bench.planner_pool import PlannerPool, PoolError, RowsFile
from bench.table61 import describe, printed_difference
from models.params import SCENARIO
from schemas.planning import StudyRequest
from services.planner.config import PlannerConfig
from services.planner.planner import PROBLEMS, OfflinePlanner
from services.planner.study import plan_pose, study_config

THESIS_TABLE_6_1 = {"4.7": (20000, 100.0), "4.17": (19598, 98.0), "4.19": (20000, 100.0),
                    "4.30": (13440, 67.2), "4.44": (18780, 93.9), "4.46": (15845, 79.2)}


class Progress:
    """A progress bar on stderr: poses done of n, verified, rate and ETA of this run."""

    def __init__(self, n: int, done: int = 0, ok: int = 0) -> None:
        self.n, self.done, self.ok, self.start_done = n, done, ok, done
        self.t0 = time.perf_counter()
        self.rate = 0.0  # [poses/s] of this run, at its newest pose
        self._lock = threading.Lock()

    def add(self, verified: bool) -> None:
        with self._lock:
            self.done += 1
            self.ok += int(verified)
            width = 30
            bar = int(width * self.done / self.n)
            self.rate = rate = ((self.done - self.start_done)
                                / max(time.perf_counter() - self.t0, 1e-9))
            eta = (self.n - self.done) / rate if rate > 0 else 0.0
            sys.stderr.write(f"\r[{'#' * bar}{'.' * (width - bar)}] {self.done}/{self.n} "
                             f"verified {self.ok}  {rate:.2f} poses/s  eta {eta:.0f} s ")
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
            "difference": printed_difference(rows),  # why it differs from Table 6.1
        }
    return out


def _config_json(config: PlannerConfig) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(config).items()}


def run(n: int, seed: int, q0_name: str, config: PlannerConfig,
        printed: PlannerConfig | None = None, rows: RowsFile | None = None) -> dict:
    """Plan n poses (seeds seed .. seed + n - 1) with ``config`` (single pass, then
    retries) and, when given, with the printed formulation ``printed``, in this process;
    the poses already in ``rows`` are not planned again."""
    q0 = np.asarray(SCENARIO.q0_a if q0_name == "a" else SCENARIO.q0_b)
    seeds = range(seed, seed + n)
    todo = rows.missing(seeds) if rows is not None else list(seeds)
    t_build = time.perf_counter()
    planner = OfflinePlanner(config)
    printed_planner = OfflinePlanner(printed) if printed is not None else None
    build_s = time.perf_counter() - t_build
    have = {} if rows is None else {k: v for k, v in rows.rows.items() if k in seeds}
    progress = Progress(n, n - len(todo), sum(bool(r["verified"]) for r in have.values()))
    for s in todo:
        row = plan_pose(s, q0, planner, printed_planner)
        have[s] = row
        if rows is not None:
            rows.add(row)
        progress.add(bool(row["verified"]))
    sys.stderr.write("\n")
    result = result_of([have[s] for s in seeds], n, seed, q0_name, config, printed)
    result.update(solver_build_s=build_s, startup_s=build_s, workers=0, remote_workers=0,
                  poses_this_run=len(todo), seeds_failed=[], complete=True,
                  throughput_poses_per_s=progress.rate if todo else None)
    return result


def run_pool(n: int, seed: int, q0_name: str, variant: str, printed: bool, workers: int,
             rows: RowsFile, remote: int = 0, listen: str | None = None,
             pool_id: str | None = None, max_wall_time: float | None = None) -> dict:
    """:func:`run` by a pool of ``workers`` planner services on this host and ``remote``
    on others (``bench.planner_pool``)."""
    seeds = range(seed, seed + n)
    todo = rows.missing(seeds)
    t0 = time.perf_counter()
    progress = None
    failed: list[int] = []
    if todo:
        with PlannerPool(workers, run_id=pool_id or f"study-{time.time_ns()}",
                         remote=remote, listen=listen) as pool:
            # every worker builds the planners first: the rate counts planning only
            pool.warm_up(StudyRequest(request_id="warm-up", seed=0, variant=variant,
                                      printed=printed, warm_up=True,
                                      max_wall_time_s=max_wall_time))
            startup_s = time.perf_counter() - t0
            progress = Progress(n, n - len(todo),
                                sum(bool(r["verified"]) for k, r in rows.rows.items()
                                    if k in seeds))

            def on_row(row: dict) -> None:
                rows.add(row)
                progress.add(bool(row["verified"]))

            failed = pool.run(todo, lambda s: StudyRequest(
                request_id=f"pose-{s}", seed=s, start_state=q0_name, variant=variant,
                printed=printed, max_wall_time_s=max_wall_time), on_row)
        sys.stderr.write("\n")
    done = [rows.rows[s] for s in seeds if s in rows.rows]
    if not done:
        raise PoolError(f"no pose was planned ({len(failed)} failed)")
    config = study_config(variant, max_wall_time)
    result = result_of(done, len(done), seed, q0_name, config,
                       study_config("thesis", max_wall_time)
                       if printed and variant != "thesis" else None)
    result.update(n_requested=n, workers=workers, remote_workers=remote,
                  poses_this_run=len(todo) - len(failed),
                  startup_s=startup_s if todo else None, seeds_failed=failed,
                  throughput_poses_per_s=progress.rate if progress else None,
                  complete=len(done) == n)
    return result


def result_of(rows: list[dict], n: int, seed: int, q0_name: str, config: PlannerConfig,
              printed: PlannerConfig | None) -> dict:
    """The report of a study from its rows (in seed order)."""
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
        if pr.get("difference"):
            print("\n".join(describe(pr["difference"])))
    print(f"causes, {variant} single pass: {result['causes']['single_pass']}")
    print(f"causes, {variant} after retries ({result['retried']} retried): "
          f"{result['causes']['after_retries']}")
    w = result["plan_wall_s"]
    print(f"plan wall time [s]: median {w['median']:.3f}  p95 {w['p95']:.3f}  max {w['max']:.3f}")


def report_rows(path: Path, json_path: Path | None) -> int:
    """``--report-rows``: the report of a rows file (``bench.planner_pool.RowsFile``) as it
    stands, nothing planned: its study's seeds from the first one up to the first one
    missing (a run in progress answers out of order), with the commit it was run at."""
    lines = path.read_text().splitlines()
    study = json.loads(lines[0])["study"]
    rows: dict[int, dict] = {}
    for line in lines[1:]:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut by an interruption
            continue
        rows[int(row["seed"])] = row
    seed, n = int(study["seed"]), 0
    while seed + n in rows:
        n += 1
    if n == 0:
        print(f"bench.offline_planning: no row of seed {seed} in {path}", file=sys.stderr)
        return 2
    variant = study["variant"]
    wall = study.get("max_wall_time")
    result = result_of([rows[seed + k] for k in range(n)], n, seed, study["q0"],
                       study_config(variant, wall), study_config("thesis", wall)
                       if study["printed"] and variant != "thesis" else None)
    result.update(study=study, rows_in_file=len(rows), complete=False)
    print_table(result, variant)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=1))
        scatter_matrix(result["rows"][:10000], json_path.with_suffix(".png"))
        print(f"wrote {json_path}")
    return 0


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
    ap.add_argument("--workers", type=int, default=0,
                    help="planner services answering over Zenoh (bench.planner_pool); "
                         "0: plan in this process")
    ap.add_argument("--remote-workers", type=int, default=0,
                    help="planner services started on other hosts, in the namespaces "
                         "<pool-id>-r<j> (bench.planner_pool)")
    ap.add_argument("--listen", default=None,
                    help="routable endpoint the remote workers connect to")
    ap.add_argument("--pool-id", default=None, help="namespace prefix of the workers")
    ap.add_argument("--rows", type=Path, default=None,
                    help="one JSON line per pose, appended as they come (default: beside "
                         "--json, .rows.jsonl)")
    ap.add_argument("--resume", action="store_true",
                    help="plan only the poses not in --rows yet (the same study and "
                         "commit); without it the rows file starts afresh")
    ap.add_argument("--report-rows", type=Path, default=None, metavar="ROWS",
                    help="plan nothing: report the rows file ROWS as it stands (of any "
                         "commit; an unfinished run's figures so far, complete: false)")
    ap.add_argument("--max-wall-time", type=float, default=None, metavar="S",
                    help="[s] IPOPT's max_wall_time for every solve (default: the "
                         "variant's 10 s): Table 6.1 counts IPOPT's own verdict, which a "
                         "loaded machine's clock must not cut")
    args = ap.parse_args(argv)
    if args.report_rows is not None:
        return report_rows(args.report_rows, args.json)
    cfg = study_config(args.variant, args.max_wall_time)
    printed = (None if args.no_printed or args.variant == "thesis"
               else study_config("thesis", args.max_wall_time))
    rows_path = args.rows or (args.json.with_suffix(".rows.jsonl") if args.json else None)
    if args.remote_workers and (args.listen is None or args.pool_id is None):
        ap.error("--remote-workers needs --listen (the endpoint they connect to) and "
                 "--pool-id (the namespaces they are started in)")
    study = {"seed": args.seed, "q0": args.q0, "variant": args.variant,
             "printed": printed is not None, "commit": source_revision()["commit"],
             **({} if args.max_wall_time is None else {"max_wall_time": args.max_wall_time})}
    if rows_path is not None and not args.resume and rows_path.exists():
        rows_path.unlink()  # a new run measures afresh
    rows = RowsFile(rows_path, study) if rows_path is not None else None
    if args.workers > 0 or args.remote_workers > 0:
        if rows is None:
            ap.error("--workers needs --json or --rows (the rows are kept per pose)")
        result = run_pool(args.n, args.seed, args.q0, args.variant, printed is not None,
                          args.workers, rows, args.remote_workers, args.listen, args.pool_id,
                          args.max_wall_time)
    else:
        result = run(args.n, args.seed, args.q0, cfg, printed, rows)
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
