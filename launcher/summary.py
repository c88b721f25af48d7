"""The one-screen summary ``make run`` prints."""

from __future__ import annotations

import sys
from pathlib import Path


def _fmt(value, spec: str = ".2f", unit: str = "") -> str:
    return "-" if value is None else f"{value:{spec}}{unit}"


def _yes_no(value) -> str:
    return "-" if value is None else ("yes" if value else "no")


def caveats(result: dict) -> list[str]:
    """What went wrong on the way, even in a successful run (the summary's first line):
    deadline misses, unsafe commands, restarts, saturated torques, failed or rejected
    online updates, injected faults, an observation move (the start state did not do)."""
    r = result
    ctl = (r.get("service_counters") or {}).get("controller") or {}
    planner = (r.get("service_counters") or {}).get("planner") or {}
    failed_updates = sum(v for k, v in planner.items()
                         if k.startswith("updates_failed_") and isinstance(v, int))
    restarts = sum(v for v in (r.get("restarts") or {}).values() if isinstance(v, int))
    counts = (
        (r.get("deadline_misses"), "deadline misses"),
        (r.get("unsafe_commands"), "unsafe commands"),
        (restarts, "restarts"),
        (ctl.get("torque_saturated"), "saturated torques"),
        (failed_updates, "failed online updates"),
        (ctl.get("updates_rejected"), "rejected online updates"),
        (len(r.get("faults_injected") or []), "injected faults"),
    )
    out = [f"{n} {what}" for n, what in counts if isinstance(n, int) and n > 0]
    if r.get("observation_move"):
        out.append("observation move first")
    return out


def summary(result: dict, path: Path) -> str:
    """The one-screen summary of a run's ``result`` written to ``path``."""
    r = result
    est = r.get("estimate_error_at_grasp") or {}
    upd = r.get("online_update_wall_ms") or {}
    restarts = {k: v for k, v in (r.get("restarts") or {}).items() if v}
    lines = [
        f"grasp {'SUCCEEDED' if r.get('success') else 'FAILED'}"
        + (f": {r['reason']}" if r.get("reason") else "")
        + (f" (with {', '.join(caveats(r))})" if caveats(r) else ""),
        f"  start (6.1{r.get('q0', '?')}), seed {_fmt(r.get('seed'), 'd')}, "
        f"{r.get('mode') or '-'}, camera scale {_fmt(r.get('camera_scale'), 'g')}"
        + (", observation move first" if r.get("observation_move") else ""),
        f"  lifted {_fmt(r.get('lift_height_m'), '.3f', ' m')}, held between the fingers: "
        f"{_yes_no(r.get('held_between_fingers'))}",
        f"  T1 / T2 / T3 = {_fmt(r.get('T1'))} / {_fmt(r.get('T2'))} / {_fmt(r.get('T3'))} s,"
        f" offline plan {_fmt(r.get('offline_plan_wall_s'), '.2f', ' s')} wall",
        f"  |G - g| at finger closing {_fmt(r.get('grasp_point_error_mm'), '.2f', ' mm')}; "
        f"estimate error {_fmt(est.get('translation_mm'), '.2f', ' mm')} / "
        f"{_fmt(est.get('rotation_deg'), '.2f', ' deg')}",
        f"  {_fmt(r.get('n_kf_updates'), 'd')} Kalman updates, "
        f"{_fmt(r.get('n_traj_updates'), 'd')} trajectory "
        f"updates (median {_fmt(upd.get('median'), '.1f', ' ms')}, p95 "
        f"{_fmt(upd.get('p95'), '.1f', ' ms')})",
        f"  deadline misses {_fmt(r.get('deadline_misses'), 'd')}, unsafe commands "
        f"{_fmt(r.get('unsafe_commands'), 'd')}, restarts {restarts or 'none'}, faults "
        f"{[f['fault'] for f in r.get('faults_injected') or []] or 'none'}",
        f"  wall {_fmt(r.get('wall_s'), '.1f', ' s')}",
        f"result: {path}",
    ]
    if r.get("rrd"):
        lines.append(f"recording: {r['rrd']} (verified: {r.get('rrd_verified')}; open with "
                     f"{Path(sys.executable).with_name('rerun')} {r['rrd']})")
    if r.get("plots"):
        lines.append(f"plots: {Path(r['plots'][0]).parent}/")
    return "\n".join(lines)
