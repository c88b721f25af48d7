"""How far a moving object's grasp-time aim moves during the plan lead and segment 1,
read from recorded runs (issue 17, the figures behind ``launcher.replan``).

``python -m bench.lead_shift RUN_DIR [RUN_DIR ...] --json F``: for every run folder
(``runs/<id>`` or bench.dynamic's ``--out`` folder ``seed<k>``, with ``result.json``
and ``messages.dgrec``) the first plan request's estimate predicts the object origin
at the executed plan's grasp time (``launcher.replan.predicted_position``); every later
valid estimate predicts it again. Printed and written per run: the largest shift during
the lead (before the plan's start) and at its end, the largest during segment 1 (against
the executed plan's own request: a re-plan's, when the run re-planned), the
grasp-point error |G - g| of the result and, from the recorded joint states and truth,
at the executed plan's T1 and once the fingers closed (T1 + T2; for runs older than
result.json's ``grasp_point_error_closed_mm``), the online updates published and the
planner's failed QPs (``updates_failed_qp``), and whether the run re-planned.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bench.report import emit
from common.convert import matrix_from_pose
from launcher.evaluation import grasp_point_error_m, nearest_sample
from launcher.message_log import read_messages
from launcher.replan import grasp_time, predicted_position
from models.robot import Robot

__all__ = ["lead_shifts", "main"]

ROBOT = Robot()


def lead_shifts(run_dir: Path) -> dict | None:
    """The figures of one run folder (module docstring), None without a plan."""
    result = json.loads((run_dir / "result.json").read_text())
    estimates: list[tuple[float, object]] = []
    states: list[tuple[float, object]] = []
    truths: list[tuple[float, object]] = []
    requests: list[float] = []
    plans: list[object] = []
    for m in read_messages(run_dir / "messages.dgrec"):
        if m.key == "estimator/object_pose" and m.envelope.valid:
            estimates.append((m.envelope.stamp, m.message))
        elif m.key == "sim/joint_state":
            states.append((m.envelope.stamp, m.message))
        elif m.key == "sim/truth":
            truths.append((m.envelope.stamp, m.message))
        elif m.key == "planner/plan_request":
            requests.append(m.envelope.stamp)
        elif m.key == "planner/plan":
            plans.append(m.message)
    if not requests or not plans:
        return None
    plan = plans[-1]  # the executed one (a re-plan comes last)
    t_start = min(s.t_start for s in plan.segments)
    t_grasp = grasp_time(plan)

    def aim_of(stamp: float) -> np.ndarray | None:
        before = [(s, e) for s, e in estimates if s <= stamp + 1e-9]
        return None if not before else predicted_position(before[-1][1], before[-1][0],
                                                          t_grasp)

    def shifts(aim: np.ndarray, t0: float, t1: float) -> list[float]:
        return [1e3 * float(np.linalg.norm(predicted_position(e, s, t_grasp) - aim))
                for s, e in estimates if t0 < s <= t1
                and getattr(e, "linear_velocity", None) is not None]

    request, executed = requests[0], requests[-1]
    first_aim, executed_aim = aim_of(request), aim_of(executed)
    if first_aim is None or executed_aim is None:
        return None
    # the lead against the first plan's aim, segment 1 against the executed plan's
    lead = shifts(first_aim, request, t_start)
    seg1 = shifts(executed_aim, t_start, t_grasp)
    swing = next(seg for seg in plan.segments if seg.name == "grasp")

    def closing_error(t: float) -> float | None:
        """|G - g| [mm] at the samples nearest to t (launcher.evaluation's figure)."""
        if not states or not truths:
            return None
        _, js = nearest_sample(states, t)
        _, tr = nearest_sample(truths, t)
        return 1e3 * grasp_point_error_m(ROBOT, np.asarray(js.q), np.asarray(js.q_h),
                                         matrix_from_pose(tr.pose_obj_in_base))
    planner = (result.get("service_counters") or {}).get("planner", {})
    return {"run": run_dir.name, "request_s": request, "start_s": t_start,
            "grasp_s": t_grasp, "lead_shift_max_mm": max(lead, default=0.0),
            "lead_shift_end_mm": lead[-1] if lead else 0.0,
            "segment1_shift_max_mm": max(seg1, default=0.0),
            "grasp_point_error_mm": result.get("grasp_point_error_mm"),
            "grasp_point_error_T1_mm": closing_error(swing.t_start),
            "grasp_point_error_closed_mm": closing_error(swing.t_start + swing.duration),
            "success": result.get("success"),
            "updates_published": planner.get("updates_published"),
            "updates_failed_qp": planner.get("updates_failed_qp"),
            "replanned": bool((result.get("replan") or {}).get("made"))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path,
                    help="run folders, or folders of them (bench.dynamic --out)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    dirs: list[Path] = []
    for d in args.runs:
        dirs += [d] if (d / "result.json").exists() else sorted(
            p.parent for p in d.glob("*/result.json"))
    rows = [r for r in (lead_shifts(d) for d in dirs) if r is not None]
    if not rows:
        print("bench.lead_shift: no run with a plan", file=sys.stderr)
        return 2
    for r in rows:
        print(f"{r['run']}: lead shift max {r['lead_shift_max_mm']:.1f} mm, end "
              f"{r['lead_shift_end_mm']:.1f} mm, segment 1 max {r['segment1_shift_max_mm']:.1f}"
              f" mm, |G - g| {r['grasp_point_error_mm'] or float('nan'):.1f} mm (closed "
              f"{r['grasp_point_error_closed_mm'] or float('nan'):.1f} mm), updates "
              f"{r['updates_published']}, failed QPs {r['updates_failed_qp']}, re-planned "
              f"{r['replanned']}")
    emit({"runs": [str(d) for d in args.runs], "rows": rows}, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
