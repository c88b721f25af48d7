"""Judging the grasp from the sim's truth, the run's figures, and the result file.

The truth is only read here, after the episode (never fed back into the loop). Success:
at the end of segment 3 the object is held between the fingers (contacts on both
fingertips) and lifted at least ``LIFT_SUCCESS`` above its support.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from common.convert import matrix_from_pose
from common.lateness import histogram_from_counters, quantile_upper_bound_us
from launcher.fault_injector import FaultInjector
from launcher.observer import Observer
from launcher.supervisor import Supervisor
from models import grasp_object, hand
from models.realism import Realism
from models.robot import Robot
from models.robot_description import FINGERTIP_LINKS
from models.rotations import rotation_angle_between
from schemas.perception import UNSAFE_KINDS

LIFT_SUCCESS = 0.05  # [m] lift above the support that counts as success


def evaluate(obs: Observer) -> dict:
    """Success and errors from the sim's truth (never fed back into the loop)."""
    with obs.lock:
        truth = obs.truth[1] if obs.truth else None
        first = obs.first_truth
    if truth is None or first is None:
        return {"success": False, "reason": "no truth received"}
    H_end = matrix_from_pose(truth.pose_obj_in_base)
    H_start = matrix_from_pose(first.pose_obj_in_base)
    lift = float(H_end[2, 3] - H_start[2, 3])
    links = {c.link for c in truth.contacts}
    held = set(FINGERTIP_LINKS) <= links
    return {"success": bool(held and lift >= LIFT_SUCCESS), "lift_height_m": lift,
            "held_between_fingers": held, "contact_links": sorted(links)}


def nearest_sample(log_: list, t: float):
    """Entry of a (stamp, ...) log nearest to t, or None."""
    if not log_:
        return None
    return min(log_, key=lambda e: abs(e[0] - t))


def grasp_errors(obs: Observer, robot: Robot, t_grasp: float) -> dict:
    """Estimate error and |G - g| (hand grasp point vs object grasp point, (4.9)) at the
    moment the fingers start closing, from the logged streams and the sim's truth."""
    with obs.lock:
        est, truth, state = (nearest_sample(obs.estimate_log, t_grasp),
                             nearest_sample(obs.truth_log, t_grasp),
                             nearest_sample(obs.state_log, t_grasp))
    out: dict = {}
    if est is not None and truth is not None:
        H_e, H_t = est[1], truth[1]
        out["estimate_error_at_grasp"] = {
            "translation_mm": float(np.linalg.norm(H_e[:3, 3] - H_t[:3, 3]) * 1e3),
            "rotation_deg": float(np.rad2deg(rotation_angle_between(H_e[:3, :3],
                                                                    H_t[:3, :3])))}
    if state is not None and truth is not None:
        out["grasp_point_error_mm"] = 1e3 * grasp_point_error_m(robot, state[1], state[2],
                                                                truth[1])
    return out


def grasp_point_error_m(robot: Robot, q: np.ndarray, q_h: np.ndarray,
                        transform_object_to_base: np.ndarray) -> float:
    """|G - g| [m]: the hand's grasp point G between the fingertips (4.9) at the joints q,
    q_h [rad] against the object's grasp point g at its true H_0^o."""
    H_h = robot.fk(q, "hand")
    G = H_h[:3, :3] @ hand.finger_points(q_h)["G"] + H_h[:3, 3]
    H_o = transform_object_to_base
    g = H_o[:3, :3] @ grasp_object.GRASP_POINT_OBJECT + H_o[:3, 3]
    return float(np.linalg.norm(G - g))


def t1_counts(obs: Observer, plan) -> dict:
    """Vision measurements (poses with status ok, i.e. Kalman measurement candidates) and
    trajectory updates whose stamps fall in the approach segment T1 of ``plan``, and the
    updates valid from inside the swing T2 (a moving object's, issue 17)."""
    t1 = next((s for s in plan.segments if s.name == "approach"), None)
    if t1 is None:
        return {}
    a, b = t1.t_start, t1.t_start + t1.duration
    t2 = next((s for s in plan.segments if s.name == "grasp"), None)
    c = b if t2 is None else t2.t_start + t2.duration
    with obs.lock:
        meas = sum(a <= t <= b for t in obs.measurements)
        upd = len({u.revision for _, u in obs.traj_updates if a <= u.valid_from <= b})
        swing = len({u.revision for _, u in obs.traj_updates if b < u.valid_from <= c})
    return {"n_measurements_T1": int(meas), "n_traj_updates_T1": int(upd),
            "n_traj_updates_T2": int(swing)}


def update_wall_stats(obs: Observer) -> dict:
    """Median and p95 of the planner's wall time per online update (IK + QP +
    re-interpolation, ``TrajectoryUpdate.compute_wall_ms``) [ms]."""
    with obs.lock:
        walls = list({u.revision: w for _, u in obs.traj_updates
                      if (w := getattr(u, "compute_wall_ms", None)) is not None}.values())
    if not walls:
        return {"n": 0, "median": None, "p95": None}
    return {"n": len(walls), "median": float(np.median(walls)),
            "p95": float(np.percentile(walls, 95))}


def estimate_error(H_est: np.ndarray, first) -> dict:
    """Error of an estimate H_0^o against the object's initial true pose [mm, deg]."""
    H_start = matrix_from_pose(first.pose_obj_in_base)
    return {
        "translation_mm": float(np.linalg.norm(H_est[:3, 3] - H_start[:3, 3]) * 1e3),
        "rotation_deg": float(np.rad2deg(rotation_angle_between(H_est[:3, :3],
                                                                H_start[:3, :3]))),
    }


def plan_durations(plan) -> dict:
    """T1, T2, T3 [s]: the durations of the approach, grasp and retreat segments."""
    durations = {s.name: s.duration for s in plan.segments}
    return {"T1": durations.get("approach"), "T2": durations.get("grasp"),
            "T3": durations.get("retreat")}


def judge_episode(obs: Observer, robot: Robot, plan, H_est: np.ndarray,
                  faults_injected: list[dict]) -> dict:
    """The result fields of an executed plan: success from the truth (with the injected
    faults as the reason of a failure), the estimate error at planning and at the grasp,
    |G - g|, the object's initial pose and the counts during T1."""
    out = evaluate(obs)
    if not out["success"] and faults_injected and out.get("reason") != "no truth received":
        out["reason"] = ("grasp failed after the injected fault(s) "
                         + ", ".join(f["fault"] for f in faults_injected)
                         + (" (the restarted controller could not resume the "
                            "plan: the arm is held)"
                            if any(f["service"] == "controller" for f in faults_injected)
                            else ""))
    with obs.lock:
        first = obs.first_truth
    if first is not None:
        out["estimate_error_at_plan"] = estimate_error(H_est, first)
        out["object_pose"] = {"position": list(first.pose_obj_in_base.position),
                              "quat_wxyz": list(first.pose_obj_in_base.quat_wxyz)}
    swing = next((s for s in plan.segments if s.name == "grasp"), None)
    if swing is not None:
        out.update(grasp_errors(obs, robot, swing.t_start))
        # and once the fingers have closed (T1 + T2): where segment-2 updates act
        closed = grasp_errors(obs, robot, swing.t_start + swing.duration)
        if "grasp_point_error_mm" in closed:
            out["grasp_point_error_closed_mm"] = closed["grasp_point_error_mm"]
    out.update(t1_counts(obs, plan))
    return out


def run_counters(obs: Observer, sup: Supervisor, faults: FaultInjector,
                 t_wall0: float, mode: str | None = None, sync: bool = False) -> dict:
    """The result fields every run has, however it ended: restarts, update and Kalman
    counts, online update times, wall time since ``t_wall0`` [s], the services' counters,
    the ``realtime`` block of the sim's loop (``mode``: the sim's), the unsafe events of
    the sim's safety monitor, the faults and the supervisor's events."""
    with obs.lock:
        statuses = {k: v.model_dump() for k, v in obs.statuses.items()}
    out: dict = {"restarts": sup.restarts()}
    # distinct revisions (injected update faults send copies of the same ones)
    out["n_traj_updates"] = len({u.revision for _, u in obs.traj_updates})
    out["n_traj_update_messages"] = len(obs.traj_updates)
    out["online_update_wall_ms"] = update_wall_stats(obs)
    out["wall_s"] = time.monotonic() - t_wall0
    out["cpu_s"] = cpu_block(sup.cpu_seconds())
    est_counters = statuses.get("estimator", {}).get("counters", {})
    out["n_kf_updates"] = est_counters.get("measurements_accepted")
    out["n_traj_updates_accepted"] = statuses.get("controller", {}).get(
        "counters", {}).get("updates_accepted")
    sim_counters = statuses.get("sim", {}).get("counters", {})
    out["deadline_misses"] = sim_counters.get("deadline_misses")
    out["realtime"] = realtime_block(mode, sim_counters)
    out["sync"] = sync_block(sync, {k: v.get("counters", {}) for k, v in statuses.items()})
    out["service_counters"] = {k: v.get("counters", {}) for k, v in statuses.items()}
    out["unsafe_events"] = unsafe_events(obs)
    out["faults_injected"] = faults.injected
    out["faults_pending"] = [f.spec() for f in faults.pending]
    out["supervisor_events"] = [{"wall_time": w, "service": n, "event": e}
                                for w, n, e in sup.events]
    return out


#: (service, counter) of every way a deterministic lockstep can lose its determinism:
#: a gate that gave up waiting, a frame's measurement that missed its time, a torque
#: the sim did not wait for, a planner reply that a wall-clock budget cut short, a joint
#: state that the transport dropped (``sim/joint_state`` may drop under congestion; the
#: estimator and the controller take every state; issue 19, common/sync.py)
SYNC_LOSSES = (("sim", "deadline_misses"), ("estimator", "sync_timeouts"),
               ("estimator", "sync_frames_missed"), ("estimator", "sync_measurements_late"),
               ("estimator", "joint_state_gaps"), ("planner", "sync_timeouts"),
               ("planner", "sync_feedback_timeouts"), ("planner", "wall_clock_limits"),
               ("controller", "sync_timeouts"), ("controller", "joint_state_gaps"))


def sync_block(enabled: bool, counters: dict[str, dict]) -> dict:
    """result.json's ``sync``: whether the run was a deterministic lockstep, each way it
    lost determinism with its count (``losses``, ``service.counter``), and
    ``deterministic``: enabled and no loss (None when a service's counters are
    missing, so it cannot be told)."""
    if not enabled:
        return {"enabled": False, "deterministic": False, "losses": {}}
    losses: dict[str, int] = {}
    known = True
    for service, name in SYNC_LOSSES:
        value = _int((counters.get(service) or {}).get(name))
        if value is None:
            known = False
        elif value:
            losses[f"{service}.{name}"] = value
    return {"enabled": True, "deterministic": (not losses) if known or losses else None,
            "losses": losses}


#: issue 15: a realtime run held real time with at least this share of fresh torques
#: and no watchdog hold
FRESH_TORQUE_RATIO_MIN = 0.995


def _int(value) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def realtime_block(mode: str | None, sim_counters: dict) -> dict:
    """result.json's ``realtime``: the sim loop's episode figures from its counters.

    ``ticks`` (physics steps), ``ticks_without_fresh_torque`` (steps not driven by a
    command taken for them: a lockstep deadline miss, a realtime command that came late
    or not at all), ``fresh_torque_ratio``, ``overruns`` (realtime steps more than one
    step behind the wall clock), ``max_lateness_ms`` (realtime), ``watchdog_holds``, and
    ``held``: in realtime, whether the loop held real time (fresh-torque ratio >=
    ``FRESH_TORQUE_RATIO_MIN`` and no watchdog hold); None in lockstep, where the wall
    clock does not pace the loop, and when the counters do not tell (the summary then
    says "real time not measured"). A figure the counters lack is None. In realtime,
    ``lateness_histogram``: ticks per lateness bin (``common.lateness``), and
    ``lateness_p50_ms`` / ``p95`` / ``p99``: upper bounds (the bins' upper edges).
    """
    ticks, fresh = _int(sim_counters.get("steps")), _int(sim_counters.get("ticks_fresh_torque"))
    holds = _int(sim_counters.get("watchdog_holds"))
    lateness = _int(sim_counters.get("max_lateness_us"))
    ratio = fresh / ticks if ticks and fresh is not None else None
    held = None  # lockstep, or a realtime run whose sim counters are missing
    if mode == "realtime" and ratio is not None and holds is not None:
        held = bool(ratio >= FRESH_TORQUE_RATIO_MIN and holds == 0)
    return {
        "mode": mode,
        "ticks": ticks,
        "ticks_without_fresh_torque": (ticks - fresh if ticks is not None and fresh is not None
                                       else None),
        "fresh_torque_ratio": ratio,
        "overruns": _int(sim_counters.get("realtime_overruns")),
        "max_lateness_ms": (lateness / 1000.0 if lateness is not None and mode == "realtime"
                            else None),
        "watchdog_holds": holds,
        "held": held,
        **_lateness(mode, sim_counters),
    }


def _lateness(mode: str | None, sim_counters: dict) -> dict:
    """The tick lateness distribution of a realtime run (module ``common.lateness``)."""
    hist = histogram_from_counters(sim_counters) if mode == "realtime" else None
    out: dict = {"lateness_histogram": hist}
    for q in (50, 95, 99):
        bound = quantile_upper_bound_us(hist, q / 100) if hist is not None else None
        out[f"lateness_p{q}_ms"] = bound / 1000.0 if bound is not None else None
    return out


def cpu_block(services: dict[str, float] | None) -> dict | None:
    """result.json's ``cpu_s``: user + system CPU [s] per service (all incarnations) and
    of the launch process (the Zenoh router, the observer, the plots), with the total;
    None where the services' CPU cannot be read (no /proc)."""
    if services is None:
        return None
    block = {name: round(v, 2) for name, v in services.items()}
    block["launch"] = round(time.process_time(), 2)
    block["total"] = round(sum(block.values()), 2)
    return block


#: the result file lists at most this many unsafe events (the counts are complete)
MAX_LISTED_EVENTS = 50


def unsafe_events(obs: Observer) -> dict:
    """The episode's unsafe events from the sim's safety monitor: the total, the count of
    each kind (every kind, zeros included) and the first ``MAX_LISTED_EVENTS`` events."""
    with obs.lock:
        events = sorted((m for _, m in obs.unsafe_events), key=lambda m: m.t_sim)
    counts = dict.fromkeys(UNSAFE_KINDS, 0)
    for m in events:
        counts[m.kind] += 1
    return {"total": len(events), "counts": counts,
            "events": [{"kind": m.kind, "t_sim": m.t_sim,
                        "detail": f"{m.where}: {m.value:.4g} (limit {m.limit:.4g})"}
                       for m in events[:MAX_LISTED_EVENTS]]}


def realism_block(profile: Realism, name: str, seed: int) -> dict:
    """The result file's ``realism``: the profile's name ("realism", "ideal" or
    "custom"), the effects that are on, every value of the profile and the episode's
    draw for ``seed`` (what the sim drew: ``Realism.draw_episode`` depends on the seed
    only)."""
    return {"profile": name, "enabled": list(profile.enabled()),
            "values": profile.to_dict(), "episode": profile.draw_episode(seed).to_dict()}


def write_result(path: Path, result: dict) -> None:
    """The result file: ``result`` as indented JSON (values JSON lacks as strings)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=str) + "\n")
