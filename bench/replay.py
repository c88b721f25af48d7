"""Replay benchmark (issue 19): one recorded episode, every service replayed against it.

``python -m bench.replay --q0 a --seed S --json PATH [--keep DIR]
[--services sim,vision,...] [--rtol R] [-- EXTRA LAUNCH ARGS]``

The episode is ``launch.py --record-images`` in its own subprocess and run folder (the
deterministic lockstep, the default; ``--no-rrd``), so that its message recording holds
every input of every service, the camera's pixels included. Then each service is run
again against that recording (:func:`replay.core.replay`, bit for bit unless
``--rtol``) and its outputs compared with the recorded ones. The report gives the
episode's outcome (a failing episode, replayed, must fail the same way: every service's
outputs reproduced), and per service whether it reproduced, how many messages of each
output were compared, the first differences and the replay's wall time.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from bench.determinism import run_once
from bench.e2e import source_revision
from replay.core import REPLAYABLE, ReplayError, Tolerance, replay
from replay.fixture import machine


def replay_all(run_dir: Path, services: list[str], tol: Tolerance) -> list[dict]:
    """Replay each of ``services`` against the run in ``run_dir``; one row each."""
    rows = []
    for service in services:
        t0 = time.monotonic()
        try:
            result = replay(run_dir, service, tol)
            row = {"service": service, "reproduced": result.ok,
                   "compared": result.compared, "differences": result.differences,
                   "after_end": result.after_end, "not_recorded": result.not_recorded}
        except ReplayError as exc:
            row = {"service": service, "reproduced": False, "error": str(exc)}
        row["wall_s"] = time.monotonic() - t0
        rows.append(row)
        n = sum(row.get("compared", {}).values())
        print(f"{service}: {'reproduced' if row['reproduced'] else 'NOT reproduced'} "
              f"({n} messages compared, {row['wall_s']:.0f} s wall)"
              + (f"; first difference: {row['differences'][0]}"
                 if row.get("differences") else "")
              + (f"; {row['error']}" if "error" in row else ""), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    """Record, replay, print and write the report; exit 0 when every service reproduced."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--q0", choices=("a", "b"), default="a")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--services", default=",".join(REPLAYABLE),
                    help="comma-separated, of " + ", ".join(REPLAYABLE))
    ap.add_argument("--rtol", type=float, default=0.0,
                    help="relative tolerance of float fields (0: bit for bit; above 0 the "
                         "sim's pixels are not compared)")
    ap.add_argument("--json", required=True, help="report file")
    ap.add_argument("--keep", type=Path, default=None, help="keep the run folder here")
    args, extra = ap.parse_known_args(argv)
    extra = [a for a in extra if a != "--"]
    services = [s for s in args.services.split(",") if s]
    report: dict = {"config": {"q0": args.q0, "seed": args.seed, "services": services,
                               "rtol": args.rtol, "extra": extra, "machine": machine(),
                               **source_revision()}}
    with tempfile.TemporaryDirectory(prefix="dyngrasp-replay-") as tmp:
        run_dir = args.keep if args.keep is not None else Path(tmp) / "run"
        result, wall = run_once(args.q0, args.seed, ["--record-images", *extra], run_dir)
        report["episode"] = {"success": result.get("success"), "reason": result.get("reason"),
                             "sync": result.get("sync"), "wall_s": wall,
                             "grasp_point_error_mm": result.get("grasp_point_error_mm"),
                             "message_log": result.get("message_log")}
        print(f"episode: success {result.get('success')}"
              + (f" ({result.get('reason')})" if result.get("reason") else "")
              + f", {wall:.0f} s wall", flush=True)
        report["replays"] = replay_all(run_dir, services,
                                       Tolerance(rtol=args.rtol, pixels=args.rtol == 0))
    report["all_reproduced"] = all(r["reproduced"] for r in report["replays"])
    Path(args.json).write_text(json.dumps(report, indent=2))
    print(f"{'every service reproduced' if report['all_reproduced'] else 'NOT reproduced'}"
          f" ({len(services)} services), report {args.json}")
    return 0 if report["all_reproduced"] else 1


if __name__ == "__main__":
    sys.exit(main())
