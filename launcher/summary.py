"""The one-screen summary ``make run`` prints.

Every field of the result may be missing (a run that failed early has few): a missing
value prints "-", never "None".
"""

from __future__ import annotations

import sys
from pathlib import Path

from models.realism import Realism


def _fmt(value, spec: str = ".2f", unit: str = "") -> str:
    """``value`` formatted with ``spec`` and ``unit``; "-" when it is missing or is not a
    number (a bool is not one)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "-"
    if spec.endswith("d") and not isinstance(value, int):
        return "-"
    return f"{value:{spec}}{unit}"


def _yes_no(value) -> str:
    return "-" if value is None else ("yes" if value else "no")


def _count(value) -> int:
    """A counter of the result: the int, or 0 when missing or not an int."""
    return value if isinstance(value, int) and not isinstance(value, bool) else 0


def unsafe_kinds(unsafe: dict) -> list[tuple[str, int, float | None]]:
    """(kind, count, sim time [s] of its first listed event or None) of every kind of
    ``result["unsafe_events"]`` that happened, in the order of its counts."""
    first: dict[str, float] = {}
    for ev in unsafe.get("events") or []:
        t = ev.get("t_sim") if isinstance(ev, dict) else None
        if isinstance(t, int | float) and ev.get("kind") not in first:
            first[ev.get("kind")] = float(t)
    return [(kind, n, first.get(kind)) for kind, n in (unsafe.get("counts") or {}).items()
            if _count(n) > 0]


def unsafe_events_text(unsafe) -> str:
    """The summary's "unsafe events" figure: "-" when the field is missing, the total,
    and when it is not 0 the counts by kind with the sim time of each kind's first event,
    e.g. "3 (torque_saturation 2 from 5.12 s, support_collision 1 from 7.80 s)"."""
    if not isinstance(unsafe, dict) or _fmt(unsafe.get("total"), "d") == "-":
        return "-"
    total = unsafe["total"]
    kinds = unsafe_kinds(unsafe)
    if total <= 0 or not kinds:
        return f"{total}"
    parts = [f"{kind} {n}" + ("" if t is None else f" from {t:.2f} s")
             for kind, n, t in kinds]
    return f"{total} ({', '.join(parts)})"


def caveats(result: dict) -> list[str]:
    """What went wrong on the way, even in a successful run (the summary's first line):
    a realtime loop that did not hold real time (first), deadline misses, realtime
    overruns, watchdog holds, stale or refused torque commands,
    unsafe events (with their kinds), restarts, saturated torques, failed or rejected
    online updates, injected faults, a refused priority or CPU set, observation moves
    (the start state did not do), a deterministic lockstep that lost its determinism
    (issue 19)."""
    r = result
    ctl = (r.get("service_counters") or {}).get("controller") or {}
    sim = (r.get("service_counters") or {}).get("sim") or {}
    planner = (r.get("service_counters") or {}).get("planner") or {}
    failed_updates = sum(_count(v) for k, v in planner.items()
                         if k.startswith("updates_failed_"))
    restarts = sum(_count(v) for v in (r.get("restarts") or {}).values())
    unsafe = r.get("unsafe_events") if isinstance(r.get("unsafe_events"), dict) else {}
    kinds = [kind for kind, _, _ in unsafe_kinds(unsafe)]
    counts = (
        (r.get("deadline_misses"), "deadline misses"),
        (sim.get("realtime_overruns"), "realtime overruns"),
        (sim.get("watchdog_holds"), "watchdog holds"),
        (_count(sim.get("torque_stale")) + _count(sim.get("torque_rejected")),
         "stale or refused torque commands"),
        (unsafe.get("total"), "unsafe events" + (f" ({', '.join(kinds)})" if kinds else "")),
        (restarts, "restarts"),
        (ctl.get("torque_saturated"), "saturated torques"),
        (failed_updates, "failed online updates"),
        (ctl.get("updates_rejected"), "rejected online updates"),
        (len(r.get("faults_injected") or []), "injected faults"),
    )
    out = [f"{n} {what}" for n, what in counts if _count(n) > 0]
    sched = r.get("scheduling") if isinstance(r.get("scheduling"), dict) else {}
    refused = [str(a.get("message") or n) for n, a in sched.items()
               if isinstance(a, dict) and a.get("ok") is False]
    if refused:
        out.append(f"scheduling not applied ({'; '.join(refused)})")
    sync = r.get("sync") if isinstance(r.get("sync"), dict) else {}
    if sync.get("enabled") and sync.get("deterministic") is not True:
        losses = sync.get("losses") or {}
        out.insert(0, "NOT deterministic: " + (", ".join(f"{n} {k}" for k, n in losses.items())
                                               or "sync counters missing"))
    rt = r.get("realtime") if isinstance(r.get("realtime"), dict) else {}
    if rt.get("held") is False:
        out.insert(0, f"did NOT hold real time: fresh torque {_pct(rt.get('fresh_torque_ratio'))}"
                      f", max lateness {_fmt(rt.get('max_lateness_ms'), '.1f', ' ms')}")
    elif r.get("mode") == "realtime" and rt.get("held") is None:
        out.insert(0, "real time not measured (no sim counters)")
    n_views = len(r.get("observation_moves") or [])
    if n_views:
        out.append(f"{n_views} observation move{'s' if n_views > 1 else ''} first")
    rp = r.get("replan") if isinstance(r.get("replan"), dict) else {}
    shifts = [c.get("shift_mm") for c in rp.get("checks") or [] if c.get("replan")]
    if rp.get("made"):
        out.append(f"re-planned in the plan lead (the aim moved {_fmt(shifts[-1], '.1f')} mm)"
                   if shifts else "re-planned in the plan lead")
    elif rp.get("refused"):
        out.append(f"a re-plan was refused ({rp['refused']}): the first plan ran")
    return out


def _pct(ratio) -> str:
    """A ratio in percent to 0.01 % (99.96 %, not a rounded 100.0 %)."""
    return _fmt(100.0 * ratio if isinstance(ratio, int | float) and not isinstance(ratio, bool)
                else None, ".2f", " %")


def realtime_text(rt) -> str:
    """The summary's loop line from result.json's ``realtime`` block, e.g. "realtime:
    15202 ticks, fresh torque 25.26 % (11362 without), 15178 overruns, max lateness
    42.0 ms, 16 watchdog holds: did NOT hold real time"; "-" without the block."""
    if not isinstance(rt, dict):
        return "-"
    verdict = {True: ": held real time", False: ": did NOT hold real time"}.get(rt.get("held"), "")
    return (f"{rt.get('mode') or '-'}: {_fmt(rt.get('ticks'), 'd')} ticks, fresh torque "
            f"{_pct(rt.get('fresh_torque_ratio'))} "
            f"({_fmt(rt.get('ticks_without_fresh_torque'), 'd')} without), "
            f"{_fmt(rt.get('overruns'), 'd')} overruns, max lateness "
            f"{_fmt(rt.get('max_lateness_ms'), '.1f', ' ms')}, "
            f"{_fmt(rt.get('watchdog_holds'), 'd')} watchdog holds{verdict}")


def realism_text(realism) -> str:
    """The summary's realism profile: "-" when the result has none, else its name, how
    many effects are on and the shorter of the two lists (so that nothing is hidden),
    e.g. "realism (14 of 14 effects on)", "ideal (1 of 14 effects on:
    object.online_updates)", "custom (12 of 14 effects on; off: camera.noise,
    object.online_updates)"."""
    if not isinstance(realism, dict) or not realism.get("profile"):
        return "-"
    on = [str(e) for e in realism.get("enabled") or []]
    every = list(Realism.switches())
    off = [e for e in every if e not in on]
    text = f"{realism['profile']} ({len(on)} of {len(every)} effects on"
    if off and len(on) <= len(off):
        text += f": {', '.join(on)}" if on else ""
    elif off:
        text += f"; off: {', '.join(off)}"
    return text + ")"


def cpu_text(cpu: dict | None) -> str:
    """``cpu_s`` of result.json as "71.0 s: sim 40.1, planner 12.0, ..." (largest first),
    or "-" when it was not measured."""
    if not cpu:
        return "-"
    parts = sorted(((n, v) for n, v in cpu.items() if n != "total"), key=lambda x: -x[1])
    return (f"{cpu.get('total', sum(v for _, v in parts)):.1f} s: "
            + ", ".join(f"{n} {v:.1f}" for n, v in parts))


def summary(result: dict, path: Path) -> str:
    """The one-screen summary of a run's ``result`` written to ``path``."""
    r = result
    est = r.get("estimate_error_at_grasp") or {}
    upd = r.get("online_update_wall_ms") or {}
    restarts = {k: v for k, v in (r.get("restarts") or {}).items() if _count(v)}
    faults = [f.get("fault") or "-" for f in r.get("faults_injected") or []]
    problems = caveats(r)
    lines = [
        f"grasp {'SUCCEEDED' if r.get('success') else 'FAILED'}"
        + (f": {r['reason']}" if r.get("reason") else "")
        + (f" (with {', '.join(problems)})" if problems else ""),
        f"  realism profile {realism_text(r.get('realism'))}",
        f"  start {f'(6.1{q0})' if (q0 := r.get('q0')) else '-'}, "
        f"seed {_fmt(r.get('seed'), 'd')}, "
        f"{r.get('mode') or '-'}"
        + (" (deterministic sync)" if (r.get("sync") or {}).get("enabled") else "")
        + f", camera scale {_fmt(r.get('camera_scale'), 'g')}"
        + "".join(f", looked again ({m.get('reason')}: {m.get('source')} view)"
                  for m in r.get("observation_moves") or []),
        f"  lifted {_fmt(r.get('lift_height_m'), '.3f', ' m')}, held between the fingers: "
        f"{_yes_no(r.get('held_between_fingers'))}",
        f"  T1 / T2 / T3 = {_fmt(r.get('T1'))} / {_fmt(r.get('T2'))} / {_fmt(r.get('T3'))} s,"
        f" offline plan {_fmt(r.get('offline_plan_wall_s'), '.2f', ' s')} wall,"
        f" plan lead {_fmt(r.get('plan_lead_s'), 'g', ' s')}",
        f"  |G - g| at finger closing {_fmt(r.get('grasp_point_error_mm'), '.2f', ' mm')}"
        + ("" if r.get("grasp_point_error_closed_mm") is None else
           f" (closed {_fmt(r['grasp_point_error_closed_mm'], '.2f', ' mm')})") + "; "
        f"estimate error {_fmt(est.get('translation_mm'), '.2f', ' mm')} / "
        f"{_fmt(est.get('rotation_deg'), '.2f', ' deg')}",
        f"  {_fmt(r.get('n_kf_updates'), 'd')} Kalman updates, "
        f"{_fmt(r.get('n_traj_updates'), 'd')} trajectory "
        f"updates (median {_fmt(upd.get('median'), '.1f', ' ms')}, p95 "
        f"{_fmt(upd.get('p95'), '.1f', ' ms')})",
        f"  deadline misses {_fmt(r.get('deadline_misses'), 'd')}, unsafe events "
        f"{unsafe_events_text(r.get('unsafe_events'))}, restarts {restarts or 'none'}, "
        f"faults {faults or 'none'}",
        f"  loop {realtime_text(r.get('realtime'))}",
        f"  wall {_fmt(r.get('wall_s'), '.1f', ' s')}; CPU {cpu_text(r.get('cpu_s'))}",
        f"result: {path}",
    ]
    if r.get("rrd"):
        lines.append(f"recording: {r['rrd']} (verified: {_yes_no(r.get('rrd_verified'))}; "
                     f"open with {Path(sys.executable).with_name('rerun')} {r['rrd']})")
    if r.get("plots"):
        lines.append(f"plots: {Path(r['plots'][0]).parent}/")
    return "\n".join(lines)
