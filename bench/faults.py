"""The fault matrix: one grasp per fault through ``launch.py --inject``.

``python -m bench.faults --seed S --json PATH [--camera-scale 0.5] [--only KIND ...]``

Each row runs the launch CLI in its own subprocess with one fault set (grammar of
common/faults.py) and reads its ``result.json``: success, the unsafe events of the sim's
safety monitor (by kind), restarts, and the counters that show the fault was carried out and handled
(frames dropped / occluded, false detections injected / gated, update copies sent /
rejected by reason). The JSON written to PATH holds one entry per fault and the total
of unsafe events. Each row also gives its ``sync`` block (issue 19): a row with a
process kill or SIGTERM runs the plain lockstep (``launch.py --sync auto``: a restart
happens at a wall-clock moment, so it cannot be reproduced), every other row the
deterministic lockstep; the summary counts both (``rows_deterministic``,
``rows_not_deterministic``) beside the successes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.report import emit

ROOT = Path(__file__).resolve().parents[1]

#: name -> faults injected (sim times of the episode: the plan starts ~3 s in)
MATRIX: dict[str, tuple[str, ...]] = {
    "kill_sim": ("kill:sim@4",),
    "kill_vision": ("kill:vision@4",),
    "kill_estimator": ("kill:estimator@4",),
    "kill_planner": ("kill:planner@4",),
    "kill_controller": ("kill:controller@4",),
    "term_estimator": ("term:estimator@4",),
    "term_controller": ("term:controller@4",),
    "drop_50pct": ("drop:0.5@0",),
    "false_detections_50pct": ("false:0.5@0",),
    "occlude_1s": ("occlude@4-5",),
    "updates_fail": ("update_fail@0",),
    "updates_stale_reordered_duplicated": ("update_stale@0", "update_reorder@0",
                                           "update_duplicate@0"),
}

#: counters worth reporting, by service
COUNTERS = {
    "sim": ("frames_dropped_fault", "frames_occluded_fault", "steps", "deadline_misses"),
    "vision": ("false_detections_injected",),
    "estimator": ("measurements_accepted", "measurements_gated", "reinitialisations"),
    "planner": ("updates_published", "updates_failed_fault", "fault_stale_copies",
                "fault_duplicates", "fault_reordered", "updates_rebased", "plans_resent"),
    "controller": ("updates_accepted", "rejected_stale", "rejected_out_of_order",
                   "rejected_duplicate", "rejected_past", "rejected_jump", "plans_rejected",
                   "plans_resumed"),
}


def run_fault(name: str, inject: tuple[str, ...], args: argparse.Namespace,
              out_dir: Path) -> dict:
    """One launch run with the faults; its summary."""
    result_path = out_dir / name / "result.json"
    cmd = [sys.executable, "launch.py", "--seed", str(args.seed), "--camera-scale",
           str(args.camera_scale), "--no-rrd", "--result", str(result_path),
           "--inject", *inject]
    t0 = time.monotonic()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                              timeout=args.timeout)
        code = proc.returncode
    except subprocess.TimeoutExpired:
        code = None
    wall = time.monotonic() - t0
    if not result_path.exists():
        return {"fault": name, "inject": list(inject), "success": False, "returncode": code,
                "reason": "no result.json", "wall_s": wall}
    r = json.loads(result_path.read_text())
    counters = r.get("service_counters", {})
    return {
        "fault": name, "inject": list(inject), "returncode": code, "wall_s": wall,
        "success": r.get("success"), "reason": r.get("reason"), "sync": r.get("sync"),
        "unsafe_events": {k: n for k, n in
                          ((r.get("unsafe_events") or {}).get("counts") or {}).items() if n},
        "unsafe_events_total": (r.get("unsafe_events") or {}).get("total"),
        "restarts": r.get("restarts"),
        "alive_after_stop": r.get("alive_after_stop"),
        "lift_height_m": r.get("lift_height_m"),
        "estimate_error_at_grasp": r.get("estimate_error_at_grasp"),
        "grasp_point_error_mm": r.get("grasp_point_error_mm"),
        "n_traj_updates": r.get("n_traj_updates"),
        "counters": {svc: {k: counters.get(svc, {}).get(k) for k in keys}
                     for svc, keys in COUNTERS.items()},
    }


def _deterministic(row: dict) -> bool | None:
    """Whether the row ran the deterministic lockstep without a loss (None: unknown)."""
    return (row.get("sync") or {}).get("deterministic")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0, help="object pose seed (6.3)")
    p.add_argument("--camera-scale", type=float, default=0.5)
    p.add_argument("--timeout", type=float, default=400.0, help="[s wall] per run")
    p.add_argument("--only", nargs="+", choices=sorted(MATRIX), default=None)
    p.add_argument("--json", required=True, help="output JSON path")
    args = p.parse_args(argv)
    out_dir = Path(tempfile.mkdtemp(prefix="bench-faults-"))
    rows = []
    for name, inject in MATRIX.items():
        if args.only and name not in args.only:
            continue
        row = run_fault(name, inject, args, out_dir)
        rows.append(row)
        print(f"{name}: success={row['success']} unsafe={row.get('unsafe_events')} "
              f"restarts={row.get('restarts')} deterministic={_deterministic(row)} "
              f"reason={row.get('reason')}", flush=True)
    summary = {"seed": args.seed, "camera_scale": args.camera_scale, "runs": len(rows),
               "successes": sum(bool(r["success"]) for r in rows),
               "rows_deterministic": sum(_deterministic(r) is True for r in rows),
               "rows_not_deterministic": sum(_deterministic(r) is not True for r in rows),
               "unsafe_events_total": sum(r.get("unsafe_events_total") or 0 for r in rows),
               "left_running_total": sum(len(r.get("alive_after_stop") or []) for r in rows),
               "faults": rows}
    emit(summary, Path(args.json))
    return 0


if __name__ == "__main__":
    sys.exit(main())
