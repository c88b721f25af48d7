"""Loop benchmark in real time (issue 15, item 5): the whole stack with the sim paced by
the wall clock, and the distribution of the 1 kHz loop's tick lateness.

``python -m bench.realtime --n N --seed S --q0 a|b --json PATH [--camera-scale S]
[-- EXTRA LAUNCH ARGS]``

Each episode is ``launch.py --mode realtime`` in its own subprocess and run folder
(``--no-rrd``; the controller, estimator, vision and camera run as in any episode). From
each ``result.json`` it takes the ``realtime`` block: the fresh-torque ratio, overruns,
watchdog holds, whether the loop held real time, and the histogram of tick lateness
(``common.lateness``: ticks per bin of upper edges 0, 0.1, 0.25, 0.5, 1, 2, 5, 10,
50 ms and above). The report gives each episode and the aggregate: the histograms
summed over the episodes with their p50 / p95 / p99 upper bounds, the fresh-torque
ratio's median and worst, the episodes that held real time, and the grasp successes.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.determinism import run_once
from bench.e2e import source_revision
from common.lateness import quantile_upper_bound_us


def aggregate(episodes: list[dict]) -> dict:
    """The episodes' realtime figures together (module docstring)."""
    hists = [e["lateness_histogram"] for e in episodes if e.get("lateness_histogram")]
    total = ({k: sum(h[k] for h in hists) for k in hists[0]} if hists else None)
    ratios = [e["fresh_torque_ratio"] for e in episodes
              if e.get("fresh_torque_ratio") is not None]
    out = {
        "episodes": len(episodes),
        "held": sum(e.get("held") is True for e in episodes),
        "successes": sum(bool(e.get("success")) for e in episodes),
        "fresh_torque_ratio_median": float(np.median(ratios)) if ratios else None,
        "fresh_torque_ratio_worst": min(ratios) if ratios else None,
        "watchdog_holds_total": sum(e.get("watchdog_holds") or 0 for e in episodes),
        "lateness_histogram": total,
    }
    for q in (50, 95, 99):
        bound = quantile_upper_bound_us(total, q / 100) if total else None
        out[f"lateness_p{q}_ms"] = bound / 1000.0 if bound is not None else None
    return out


def main(argv: list[str] | None = None) -> int:
    """Run, print and write the report; exit 0 when every episode held real time."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3, help="episodes")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--q0", choices=("a", "b"), default="a")
    ap.add_argument("--camera-scale", type=float, default=1.0)
    ap.add_argument("--json", required=True, help="report file")
    args, extra = ap.parse_known_args(argv)
    extra = [a for a in extra if a != "--"]
    report: dict = {"config": {"n": args.n, "seed": args.seed, "q0": args.q0,
                               "camera_scale": args.camera_scale, "extra": extra,
                               **source_revision()},
                    "episodes": [], "aggregate": None}
    with tempfile.TemporaryDirectory(prefix="dyngrasp-realtime-") as tmp:
        for i in range(args.n):
            seed = args.seed + i
            result, wall = run_once(args.q0, seed, ["--mode", "realtime", "--camera-scale",
                                                    str(args.camera_scale), *extra],
                                    Path(tmp) / f"run{i}")
            rt = result.get("realtime") or {}
            row = {"seed": seed, "success": result.get("success"),
                   "reason": result.get("reason"), "wall_s": wall,
                   "cpu_s": result.get("cpu_s"), **rt}
            report["episodes"].append(row)
            print(f"seed {seed}: success {row['success']}, held {rt.get('held')}, fresh "
                  f"torque {rt.get('fresh_torque_ratio')}, holds {rt.get('watchdog_holds')}, "
                  f"lateness p95 <= {rt.get('lateness_p95_ms')} ms, max "
                  f"{rt.get('max_lateness_ms')} ms, {wall:.0f} s wall", flush=True)
            report["aggregate"] = aggregate(report["episodes"])
            Path(args.json).write_text(json.dumps(report, indent=2))
    agg = report["aggregate"]
    print(f"{agg['held']} / {agg['episodes']} episodes held real time; lateness p50 <= "
          f"{agg['lateness_p50_ms']} ms, p95 <= {agg['lateness_p95_ms']} ms, p99 <= "
          f"{agg['lateness_p99_ms']} ms; report {args.json}")
    return 0 if agg["held"] == agg["episodes"] else 1


if __name__ == "__main__":
    sys.exit(main())
