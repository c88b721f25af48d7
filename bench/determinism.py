"""Reproducibility benchmark (issue 19): the same episode several times, result files
compared figure by figure.

``python -m bench.determinism --q0 a --seed S --runs 3 --json PATH [--sync on|off]
[--camera-scale S] [--ideal | --realism] [-- EXTRA LAUNCH ARGS]``

Each run is ``launch.py`` in its own subprocess and run folder (``--no-rrd``: the
recording does not feed back into the loop; ``--keep DIR`` keeps the folders, with
their message recordings, to compare or replay). The figures compared are every field of
``result.json`` except those that measure the wall clock or name the run
(:data:`WALL_FIELDS`, :data:`WALL_COUNTERS`): a deterministic lockstep gives equal
figures in every run, to floating-point reproducibility (``--rtol``, default 0: bit
for bit). The report lists, per run, the figures that differ from run 1 (the first
difference printed), and ``identical``: whether all runs agree.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.e2e import source_revision

#: result fields that measure the wall clock, name the run or its files
WALL_FIELDS = {"run_id", "wall_s", "cpu_s", "offline_plan_wall_s", "online_update_wall_ms",
               "plots", "rrd", "rrd_verified", "scheduling", "supervisor_events",
               "alive_after_stop", "viewer_url", "message_log"}
#: service counters that count wall-clock events: waits and their lengths, heartbeat
#: reports, processing times, states sent again after a wall-clock pause, and what the
#: services did after the episode (the stack runs on until it is stopped)
WALL_COUNTERS = re.compile(
    r"(_us(_|$)|_ms(_|$)|_us_max|_ms_max|^sync_wait|^sync_waits$|^states_republished$"
    r"|^revision_feedback$|received$|gaps$|^processing|^compute|^render_wait"
    r"|^frames_late$)")


def comparable(result: dict) -> dict:
    """The figures of one result that a deterministic run reproduces."""
    out = {k: v for k, v in result.items() if k not in WALL_FIELDS}
    counters = out.pop("service_counters", {}) or {}
    out["service_counters"] = {
        service: {k: v for k, v in c.items() if not WALL_COUNTERS.search(k)}
        for service, c in counters.items()}
    return out


def differences(a, b, path: str = "", rtol: float = 0.0) -> list[str]:
    """Where ``b`` differs from ``a`` (paths with both values), depth first."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                out.append(f"{path}/{k}: {'missing' if k not in a else a[k]!r} vs "
                           f"{'missing' if k not in b else b[k]!r}")
            else:
                out += differences(a[k], b[k], f"{path}/{k}", rtol)
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} vs {len(b)} items"]
        out = []
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out += differences(x, y, f"{path}[{i}]", rtol)
        return out
    if isinstance(a, float) and isinstance(b, float) and rtol > 0:
        same = math.isclose(a, b, rel_tol=rtol, abs_tol=0.0) or (
            math.isnan(a) and math.isnan(b))
        return [] if same else [f"{path}: {a!r} vs {b!r}"]
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]


def run_once(q0: str, seed: int, extra: list[str], out: Path) -> tuple[dict, float]:
    """One ``launch.py`` episode; (its result, wall time [s])."""
    result = out / "result.json"
    t0 = time.monotonic()
    subprocess.run([sys.executable, "launch.py", "--q0", q0, "--seed", str(seed),
                    "--no-rrd", "--result", str(result), *extra],
                   cwd=Path(__file__).resolve().parents[1], check=False,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.monotonic() - t0
    if not result.exists():
        return {"success": False, "reason": "no result file"}, wall
    return json.loads(result.read_text()), wall


def main(argv: list[str] | None = None) -> int:
    """Run, compare, print and write the report; exit 0 when all runs agree."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--q0", choices=("a", "b"), default="a")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--sync", choices=("auto", "on", "off"), default="auto")
    ap.add_argument("--rtol", type=float, default=0.0,
                    help="relative tolerance of float figures (0: bit for bit)")
    ap.add_argument("--json", required=True, help="report file")
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep each run's folder (result.json, messages.dgrec) here")
    args, extra = ap.parse_known_args(argv)
    extra = [a for a in extra if a != "--"]
    report: dict = {"config": {"q0": args.q0, "seed": args.seed, "runs": args.runs,
                               "sync": args.sync, "rtol": args.rtol, "extra": extra,
                               **source_revision()},
                    "runs": [], "identical": None}
    results: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="dyngrasp-determinism-") as tmp:
        base = args.keep if args.keep is not None else Path(tmp)
        for i in range(args.runs):
            result, wall = run_once(args.q0, args.seed, ["--sync", args.sync, *extra],
                                    base / f"run{i + 1}")
            results.append(comparable(result))
            diffs = differences(results[0], results[-1], rtol=args.rtol) if i else []
            report["runs"].append({
                "run": i + 1, "wall_s": wall, "success": result.get("success"),
                "reason": result.get("reason"), "sync": result.get("sync"),
                "grasp_point_error_mm": result.get("grasp_point_error_mm"),
                "n_traj_updates": result.get("n_traj_updates"),
                "n_kf_updates": result.get("n_kf_updates"),
                "differences_from_run_1": diffs})
            print(f"run {i + 1}: success {result.get('success')}, |G - g| "
                  f"{result.get('grasp_point_error_mm')} mm, {result.get('n_kf_updates')} "
                  f"Kalman / {result.get('n_traj_updates')} trajectory updates, "
                  f"{len(diffs)} figures differ from run 1"
                  + (f" (first: {diffs[0]})" if diffs else "") + f", {wall:.0f} s wall",
                  flush=True)
            report["identical"] = all(not r["differences_from_run_1"] for r in report["runs"])
            Path(args.json).write_text(json.dumps(report, indent=2))
    print(f"{'identical' if report['identical'] else 'NOT identical'}: {args.runs} runs of "
          f"seed {args.seed} ({args.q0}), report {args.json}")
    return 0 if report["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
