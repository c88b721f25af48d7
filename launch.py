"""Start and supervise the dyngrasp stack, run one grasp, evaluate it, write the result.

``python launch.py [--q0 a|b] [--seed N | --object x,y,z,alpha,beta,gamma]
[--mode lockstep|realtime] [--camera-scale S] [--result PATH] [--rrd PATH] [--viewer]
[--inject FAULT@T ...]``

Every service runs as its own OS process (``launcher.supervisor``) in one Zenoh namespace;
this process listens on a loopback port that all services connect to. The task:
reset the episode -> observe until the estimate is valid -> offline plan query ->
execute (the controller tracks the plan; the planner streams online updates when it
has them) -> evaluate against the sim's truth. Exit code 0 only if the grasp
succeeded: at the end of segment 3 the object is held between the fingers (contacts on
both fingertips) and lifted at least 5 cm above its support.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.bus import Bus, BusConfig, BusError, QueryError, stack_deployment
from common.convert import matrix_from_pose, pose_from_matrix
from common.faults import KINDS, Fault, FaultSpecError, for_service, parse_fault
from common.recording import Recorder, merge_recordings, verify_recording
from launcher.report import log_trajectory, write_plots
from launcher.supervisor import ServiceSpec, Supervisor
from models import grasp_object, hand
from models.params import CAMERA, LIMITS, SCENARIO
from models.robot import Robot
from models.rotations import rotation_angle_between
from schemas import topics
from schemas.planning import MoveRequest, PlanOptions, PlanRequest
from schemas.system import EpisodeResetRequest

log = logging.getLogger("launch")
TAU_RATED = np.asarray(LIMITS.tau_max) / 0.4  # [N m] rated torques (Table A.8 / 0.4)
LIFT_SUCCESS = 0.05  # [m] lift above the support that counts as success
FINGERTIPS = {"sdh2_finger_1_distal_link", "sdh2_finger_3_distal_link"}
SERVICES = ("sim", "vision", "estimator", "planner", "controller")
OBSERVATION_POSE = np.asarray(SCENARIO.q0_a)  # [rad] (6.1a): the (6.3) region in view


class LaunchError(Exception):
    """The run could not be carried out (a service did not come up, a query failed)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_table(run_id: str, port: int, args: argparse.Namespace) -> list[ServiceSpec]:
    """The services of one run, as data.

    Secured unless ``args.access_control`` is false: launch.py's session is the Zenoh
    router that enforces ``deploy/access_control.json5`` and every service is a client of
    it, authenticated with its own per-run credentials (``common.bus.stack_deployment``,
    docs/deployment.md). Unsecured, every service is a peer that also listens on an
    OS-chosen loopback port, so that gossip connects the peers directly (one hop).
    """
    deployment = stack_deployment(run_id) if getattr(args, "access_control", True) else None

    def common_for(service: str) -> tuple[str, ...]:
        head = ("--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}")
        if deployment is None:
            return (*head, "--listen", "tcp/127.0.0.1:0")
        return (*head, *deployment.cli_args(service))

    rrd: tuple[str, ...] = ()
    if args.rrd_dir is not None:  # every service logs into the run's recording
        rrd = ("--rrd-dir", str(args.rrd_dir), "--recording-id", run_id)
        if getattr(args, "viewer_url", None):
            rrd = (*rrd, "--viewer", args.viewer_url)
    sim = (*common_for("sim"), "--mode", args.mode, "--camera-scale", str(args.camera_scale),
           "--camera-rate", str(args.camera_rate), *rrd)
    injected = list(getattr(args, "inject", None) or [])
    return [
        ServiceSpec("sim", "services.sim", (*sim, *fault_args(injected, "sim"))),
        ServiceSpec("vision", "services.vision",
                    (*common_for("vision"), *rrd, *fault_args(injected, "vision"))),
        ServiceSpec("estimator", "services.estimator", (*common_for("estimator"), *rrd)),
        ServiceSpec("planner", "services.planner",
                    (*common_for("planner"), *rrd, *fault_args(injected, "planner"))),
        ServiceSpec("controller", "services.controller", (*common_for("controller"), *rrd)),
    ]


def fault_args(injected: list[Fault], service: str) -> tuple[str, ...]:
    """``--fault SPEC`` arguments of the faults a service carries out itself."""
    return tuple(a for f in for_service(injected, service) for a in ("--fault", f.spec()))


@dataclass
class Observer:
    """What launch.py watches on the bus (truth only for evaluation, never fed back)."""

    statuses: dict[str, object] = field(default_factory=dict)
    estimate: tuple[float, bool, object] | None = None  # (stamp, valid, msg)
    state: tuple[float, object] | None = None
    truth: tuple[float, object] | None = None
    first_truth: object | None = None
    measurements: list[float] = field(default_factory=list)  # stamps of vision poses
    traj_updates: list[tuple[float, object]] = field(default_factory=list)
    plans: list[object] = field(default_factory=list)
    estimate_log: list[tuple[float, np.ndarray]] = field(default_factory=list)
    truth_log: list[tuple[float, np.ndarray]] = field(default_factory=list)
    state_log: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)
    unsafe_commands: int = 0
    rec: Recorder | None = None
    robot: Robot | None = None  # for the image-bounds margin in the recording
    lock: threading.Lock = field(default_factory=threading.Lock)

    def attach(self, bus: Bus) -> None:
        bus.subscribe(topics.STATUS, self._on_status)
        bus.subscribe(topics.OBJECT_POSE, self._on_estimate)
        bus.subscribe(topics.JOINT_STATE, self._on_state)
        bus.subscribe(topics.TRUTH, self._on_truth)
        bus.subscribe(topics.CAMERA_POSE, self._on_measurement)
        bus.subscribe(topics.PLAN, lambda env, m: self.plans.append(m))
        bus.subscribe(topics.UPDATE, self._on_update)
        bus.subscribe(topics.TORQUE, self._on_torque)

    def _on_update(self, env, msg) -> None:
        with self.lock:
            self.traj_updates.append((env.stamp, msg))
        if self.rec is not None:
            self.rec.time(msg.valid_from)
            self.rec.scalars("plots/timeline/trajectory_update", 2.0)  # as Fig. 6.13

    def image_margin_px(self, H_obj_in_base: np.ndarray, q: np.ndarray) -> float | None:
        """Margin of the estimated object origin's projection (4.34) to the image bounds
        (4.36) at joints q [px, full resolution]; < 0 outside."""
        if self.robot is None:
            return None
        H_c = self.robot.fk(np.asarray(q), "camera")
        p_c = H_c[:3, :3].T @ (H_obj_in_base[:3, 3] - H_c[:3, 3])
        if p_c[2] <= 0.0:
            return None
        u = CAMERA.fx * p_c[0] / p_c[2] + CAMERA.cx
        v = CAMERA.fy * p_c[1] / p_c[2] + CAMERA.cy
        lo, hi = np.asarray(LIMITS.image_min), np.asarray(LIMITS.image_max)
        return float(min(u - lo[0], hi[0] - u, v - lo[1], hi[1] - v))

    def clear_episode(self) -> None:
        with self.lock:
            self.first_truth = None
            self.estimate = None
            for log_ in (self.measurements, self.traj_updates, self.plans, self.estimate_log,
                         self.truth_log, self.state_log):
                log_.clear()

    def _on_measurement(self, env, msg) -> None:
        if msg.status == "ok":
            with self.lock:
                self.measurements.append(msg.image_stamp)
            if self.rec is not None:
                self.rec.time(msg.image_stamp)
                self.rec.scalars("plots/timeline/kalman_measurement", 1.0)  # as Fig. 6.13

    def _on_torque(self, env, msg) -> None:
        tau = np.asarray(msg.tau)
        if not np.all(np.isfinite(tau)) or np.any(np.abs(tau) > TAU_RATED):
            with self.lock:
                self.unsafe_commands += 1
        if self.rec is not None and msg.step % 10 == 0:  # 100 Hz of the 1 kHz commands
            self.rec.time(env.stamp)
            self.rec.scalars("plots/torque/tau_over_limit", tau / np.asarray(LIMITS.tau_max))

    def _on_status(self, _env, msg) -> None:
        with self.lock:
            self.statuses[msg.service] = msg

    def _on_estimate(self, env, msg) -> None:
        with self.lock:
            self.estimate = (env.stamp, env.valid, msg)
            if env.valid and (not self.estimate_log
                              or env.stamp - self.estimate_log[-1][0] >= 0.05):
                H = matrix_from_pose(msg.pose_obj_in_base)
                self.estimate_log.append((env.stamp, H))
                if self.rec is not None:
                    self.rec.time(env.stamp)  # (vision and estimator log the poses)
                    margin = (None if self.state is None
                              else self.image_margin_px(H, np.asarray(self.state[1].q)))
                    if margin is not None:
                        self.rec.scalars("plots/image_bounds_margin_px", margin)

    def _on_state(self, env, msg) -> None:
        with self.lock:
            self.state = (env.stamp, msg)
            if not self.state_log or env.stamp - self.state_log[-1][0] >= 0.05:
                self.state_log.append((env.stamp, np.asarray(msg.q), np.asarray(msg.q_h)))

    def _on_truth(self, env, msg) -> None:
        with self.lock:
            self.truth = (env.stamp, msg)
            if self.first_truth is None:
                self.first_truth = msg
            if not self.truth_log or env.stamp - self.truth_log[-1][0] >= 0.05:
                self.truth_log.append((env.stamp, matrix_from_pose(msg.pose_obj_in_base)))

    def sim_time(self) -> float:
        with self.lock:
            return -1.0 if self.state is None else self.state[0]


def _wait(predicate, timeout: float, what: str, period: float = 0.05,
          abort=None) -> None:
    """Wait until predicate() holds; ``abort()`` returning a reason ends the wait early."""
    deadline = time.monotonic() + timeout
    while not predicate():
        reason = abort() if abort is not None else None
        if reason:
            raise LaunchError(reason)
        if time.monotonic() > deadline:
            raise LaunchError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(period)


def parse_inject(text: str) -> Fault:
    """One ``--inject`` spec (grammar of common/faults.py) -> Fault."""
    try:
        return parse_fault(text)
    except FaultSpecError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


SIGNALS = {"kill": signal.SIGKILL, "term": signal.SIGTERM}


class FaultInjector:
    """Fires the faults at their episode sim times through the supervisor.

    What a fault does to the run, by service (the supervisor restarts each one):
    vision / estimator -- the estimate keeps its last value until the restarted service
    measures again, the controller goes on with the plan it has; planner -- no online
    updates until it is back, the controller goes on with the last plan/update;
    controller -- meanwhile the sim holds (watchdog / missed lockstep deadlines); the
    restarted controller reports that it has no plan, the planner's online loop re-sends
    the reference it had, and the controller joins it if the arm is still near it
    (services.controller.node.RESUME_TOLERANCE), else it holds the arm and the grasp
    fails safely; sim -- the physics state lives in the sim process, so the episode
    cannot go on: the run is ended as lost.
    """

    def __init__(self, faults: list[Fault], sup: Supervisor, obs: Observer,
                 t_wall0: float) -> None:
        self.pending = sorted(for_service(faults, "launch"), key=lambda f: f.t0)
        # the services carry out their own faults (``--fault``); listed here as injected
        self.injected: list[dict] = [
            {"fault": f.spec(), "kind": f.kind, "service": f.service, "t_sim_requested": f.t0,
             "t_sim_end": None if f.t1 == float("inf") else f.t1}
            for f in faults if f.service != "launch"]
        self.sup, self.obs, self.t_wall0 = sup, obs, t_wall0
        self.episode_lost: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="faults", daemon=True)

    def start(self) -> None:
        if self.pending:
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _loop(self) -> None:
        while self.pending and not self._stop.wait(0.005):
            t = self.obs.sim_time()
            while self.pending and t >= self.pending[0].t0:
                self._fire(self.pending.pop(0), t)

    def _fire(self, fault: Fault, t: float) -> None:
        pid = self.sup.pid(fault.target)
        self.sup.kill(fault.target, SIGNALS[fault.kind])
        entry = {"fault": fault.spec(), "kind": fault.kind,
                 "service": fault.target, "pid": pid, "t_sim_requested": fault.t0,
                 "t_sim": t, "wall_time": time.time(),
                 "t_wall_since_start": time.monotonic() - self.t_wall0}
        self.injected.append(entry)
        log.warning("fault injected: %s at sim %.3f s (pid %d)", entry["fault"], t, pid)
        if fault.target == "sim":
            # let the supervisor restart it (so that the restart is counted and the new
            # process is stopped with the others), then end the episode
            n0 = self.sup.restarts()["sim"]
            deadline = time.monotonic() + 3.0
            while self.sup.restarts()["sim"] == n0 and time.monotonic() < deadline:
                time.sleep(0.05)
            self.episode_lost = (f"the sim was killed at sim time {t:.2f} s ({entry['fault']}): "
                                 "the episode's physics state is lost")


def parse_object(text: str) -> np.ndarray:
    """'x,y,z,alpha,beta,gamma' (m, deg as in (6.3)) -> H_0^o."""
    vals = [float(v) for v in text.split(",")]
    if len(vals) != 6:
        raise argparse.ArgumentTypeError("--object needs x,y,z,alpha,beta,gamma")
    a, b, g = np.deg2rad(vals[3:])
    return grasp_object.transform_object_to_base(vals[:3], a, b, g)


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
    held = FINGERTIPS <= links
    out = {"success": bool(held and lift >= LIFT_SUCCESS), "lift_height_m": lift,
           "held_between_fingers": held, "contact_links": sorted(links)}
    return out


def _nearest(log_: list, t: float):
    """Entry of a (stamp, ...) log nearest to t, or None."""
    if not log_:
        return None
    return min(log_, key=lambda e: abs(e[0] - t))


def grasp_errors(obs: Observer, robot: Robot, t_grasp: float) -> dict:
    """Estimate error and |G - g| (hand grasp point vs object grasp point, (4.9)) at the
    moment the fingers start closing, from the logged streams and the sim's truth."""
    with obs.lock:
        est, truth, state = (_nearest(obs.estimate_log, t_grasp),
                             _nearest(obs.truth_log, t_grasp), _nearest(obs.state_log, t_grasp))
    out: dict = {}
    if est is not None and truth is not None:
        H_e, H_t = est[1], truth[1]
        out["estimate_error_at_grasp"] = {
            "translation_mm": float(np.linalg.norm(H_e[:3, 3] - H_t[:3, 3]) * 1e3),
            "rotation_deg": float(np.rad2deg(rotation_angle_between(H_e[:3, :3],
                                                                    H_t[:3, :3])))}
    if state is not None and truth is not None:
        H_h = robot.fk(state[1], "hand")
        G = H_h[:3, :3] @ hand.finger_points(state[2])["G"] + H_h[:3, 3]
        g = truth[1][:3, :3] @ grasp_object.GRASP_POINT_OBJECT + truth[1][:3, 3]
        out["grasp_point_error_mm"] = float(np.linalg.norm(G - g) * 1e3)
    return out


def t1_counts(obs: Observer, plan) -> dict:
    """Vision measurements (poses with status ok, i.e. Kalman measurement candidates) and
    trajectory updates whose stamps fall in the approach segment T1 of ``plan``."""
    t1 = next((s for s in plan.segments if s.name == "approach"), None)
    if t1 is None:
        return {}
    a, b = t1.t_start, t1.t_start + t1.duration
    with obs.lock:
        meas = sum(a <= t <= b for t in obs.measurements)
        upd = len({u.revision for _, u in obs.traj_updates if a <= u.valid_from <= b})
    return {"n_measurements_T1": int(meas), "n_traj_updates_T1": int(upd)}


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
    """Error of an estimate against the object's initial true pose."""
    H_start = matrix_from_pose(first.pose_obj_in_base)
    return {
        "translation_mm": float(np.linalg.norm(H_est[:3, 3] - H_start[:3, 3]) * 1e3),
        "rotation_deg": float(np.rad2deg(rotation_angle_between(H_est[:3, :3],
                                                                H_start[:3, :3]))),
    }


def run(args: argparse.Namespace) -> dict:
    """One episode; returns the result dictionary."""
    run_id = f"run-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:4]}"
    run_dir = Path(args.out) / run_id if args.result is None else Path(args.result).parent
    run_dir.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    result: dict = {"run_id": run_id, "mode": args.mode, "q0": args.q0, "seed": args.seed,
                    "camera_scale": args.camera_scale, "success": False}
    args.rrd_dir = None if args.no_rrd else run_dir / "rrd"
    viewer, args.viewer_url = None, None
    if getattr(args, "viewer", False) and args.rrd_dir is not None:
        viewer, args.viewer_url = start_viewer(_free_port())
    sup = Supervisor(process_table(run_id, port, args), run_dir / "logs")
    rec = Recorder("launch", args.rrd_dir, run_id, args.viewer_url)
    robot = Robot()
    obs = Observer(rec=rec if rec.enabled else None, robot=robot)
    t_wall0 = time.monotonic()
    faults = FaultInjector(list(getattr(args, "inject", None) or []), sup, obs, t_wall0)

    def lost() -> str | None:
        return faults.episode_lost

    deployment = stack_deployment(run_id) if getattr(args, "access_control", True) else None
    with Bus(BusConfig.loopback(run_id, "launch", listen_port=port,
                                **({} if deployment is None
                                   else deployment.router_options("launch")))) as bus:
        obs.attach(bus)
        sup.start()
        try:
            _wait(lambda: set(SERVICES) <= set(obs.statuses), args.startup_timeout,
                  "heartbeats of " + ", ".join(SERVICES))
            log.info("all services up after %.1f s", time.monotonic() - t_wall0)
            if args.object is not None:
                req = EpisodeResetRequest(start_state=args.q0,
                                          pose_obj_in_base=pose_from_matrix(args.object))
            else:
                req = EpisodeResetRequest(start_state=args.q0, seed=args.seed)
            t_before = obs.sim_time()
            _, reply = bus.query(topics.RESET, req)
            if not reply.ok:
                raise LaunchError(f"episode reset refused: {reply.message}")
            # the new episode starts at sim time 0: wait until the streams show it
            _wait(lambda: obs.sim_time() < t_before or t_before < 0.05, 10.0, "the reset")
            obs.clear_episode()
            faults.start()  # fault times are sim times of this episode
            plan, H_est = observe_and_plan(bus, obs, args, run_id, result, lost)
            durations = {s.name: s.duration for s in plan.segments}
            result.update({"T1": durations.get("approach"), "T2": durations.get("grasp"),
                           "T3": durations.get("retreat")})
            # the planner published the plan to the controller itself (planner/plan)
            t_end = max(s.t_start + s.duration for s in plan.segments)
            log.info("plan received (%.2f s wall), executing until t = %.2f s",
                     result["offline_plan_wall_s"], t_end)
            _wait(lambda: obs.sim_time() > t_end + args.settle, args.execute_timeout,
                  "the end of the plan", abort=lost)
            time.sleep(0.3)
            if lost():
                raise LaunchError(lost())
            result.update(evaluate(obs))
            if not result["success"] and faults.injected:
                result["reason"] = ("grasp failed after the injected fault(s) "
                                    + ", ".join(f["fault"] for f in faults.injected)
                                    + (" (the restarted controller could not resume the "
                                       "plan: the arm is held)"
                                       if any(f["service"] == "controller"
                                              for f in faults.injected) else ""))
            with obs.lock:
                first = obs.first_truth
            if first is not None:
                result["estimate_error_at_plan"] = estimate_error(H_est, first)
                result["object_pose"] = {"position": list(first.pose_obj_in_base.position),
                                         "quat_wxyz": list(first.pose_obj_in_base.quat_wxyz)}
            t_grasp = next(s.t_start for s in plan.segments if s.name == "grasp")
            result.update(grasp_errors(obs, robot, t_grasp))
            result.update(t1_counts(obs, plan))
        except (LaunchError, QueryError, BusError) as exc:
            result["reason"] = str(exc)
            log.error("%s", exc)
        finally:
            faults.stop()
            with obs.lock:
                statuses = {k: v.model_dump() for k, v in obs.statuses.items()}
            result["restarts"] = sup.restarts()
            # distinct revisions (injected update faults send copies of the same ones)
            result["n_traj_updates"] = len({u.revision for _, u in obs.traj_updates})
            result["n_traj_update_messages"] = len(obs.traj_updates)
            result["online_update_wall_ms"] = update_wall_stats(obs)
            result["wall_s"] = time.monotonic() - t_wall0
            est_counters = statuses.get("estimator", {}).get("counters", {})
            result["n_kf_updates"] = est_counters.get("measurements_accepted")
            result["n_traj_updates_accepted"] = statuses.get("controller", {}).get(
                "counters", {}).get("updates_accepted")
            sim_counters = statuses.get("sim", {}).get("counters", {})
            result["deadline_misses"] = sim_counters.get("deadline_misses")
            result["service_counters"] = {k: v.get("counters", {}) for k, v in statuses.items()}
            result["unsafe_commands"] = obs.unsafe_commands
            result["faults_injected"] = faults.injected
            result["faults_pending"] = [f.spec() for f in faults.pending]
            result["supervisor_events"] = [{"wall_time": w, "service": n, "event": e}
                                           for w, n, e in sup.events]
            sup.stop()
            result["alive_after_stop"] = [n for n, a in sup.alive().items() if a]
    report(run_dir, obs, rec, robot, result, args.rrd)
    if viewer is not None:
        result["viewer_url"] = args.viewer_url
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            viewer.terminate()  # a headless server holds no window the user looks at
            viewer.wait(10)
    return result


def report(run_dir: Path, obs: Observer, rec: Recorder, robot: Robot, result: dict,
           rrd_path: str | None = None) -> None:
    """The run's plots, the plan in the recording, and the merged, verified ``run.rrd``."""
    with obs.lock:
        plans = list(obs.plans)
        updates = list(obs.traj_updates)
        events = {"Kalman measurement": list(obs.measurements),
                  "trajectory update": [u.valid_from for _, u in updates]}
    grasp_plans = [p for p in plans if any(s.name == "approach" for s in p.segments)]
    labelled = [("offline", grasp_plans[0].segments)] if grasp_plans else []
    labelled += [(f"update_{u.revision}", u.segments) for _, u in updates]
    try:
        result["plots"] = [str(p) for p in write_plots(run_dir / "plots", labelled, events)]
    except Exception as exc:  # plots must not spoil the result of a run
        log.warning("plots failed: %s", exc)
    if not rec.enabled:
        return
    for label, segs in labelled:
        log_trajectory(rec, robot, segs, label)
    rec.close()
    parts = sorted((run_dir / "rrd").glob("*.rrd"))
    out = Path(rrd_path) if rrd_path else run_dir / "run.rrd"
    out.parent.mkdir(parents=True, exist_ok=True)
    if merge_recordings(parts, out):
        result["rrd"] = str(out)
        result["rrd_verified"] = verify_recording(out)


def start_viewer(port: int) -> tuple[subprocess.Popen, str]:
    """The Rerun viewer for ``--viewer``: the native viewer when there is a display, else
    a headless gRPC server (connect a viewer later with ``rerun --connect URL``). Returns
    the process and the URL the recorders stream to."""
    rerun = Path(sys.executable).with_name("rerun")
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    cmd = [str(rerun), "--port", str(port)] + (["--serve-grpc"] if headless else [])
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:  # wait until it listens
        if proc.poll() is not None:
            raise LaunchError(f"the Rerun viewer exited at once ({' '.join(cmd)})")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.1)
    else:
        proc.kill()
        raise LaunchError(f"the Rerun viewer did not listen on port {port} within 20 s")
    log.info("Rerun %s at %s%s", "server" if headless else "viewer", url,
             f" (no display: connect with `rerun --connect {url}`)" if headless else "")
    return proc, url


def _valid_estimate_after(obs: Observer, t_min: float) -> bool:
    with obs.lock:
        return obs.estimate is not None and obs.estimate[1] and obs.estimate[0] > t_min


def request_plan(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                 result: dict):
    """The offline plan query for the newest estimate, from the measured joint state."""
    with obs.lock:
        _, _, est = obs.estimate
        q_now = np.asarray(obs.state[1].q)
    t_req = time.monotonic()
    t_plan = obs.sim_time() + args.plan_lead
    _, plan = bus.query(topics.PLAN_REQUEST, PlanRequest(
        request_id=run_id, q0=q_now, pose_obj_in_base=est.pose_obj_in_base,
        t_start=t_plan, options=PlanOptions(start_state=args.q0)), timeout=args.plan_timeout)
    result["offline_plan_wall_s"] = time.monotonic() - t_req
    return plan, matrix_from_pose(est.pose_obj_in_base), t_plan


def move_to_observe(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                    why: str, lost) -> dict:
    """Move the arm at rest to the observation pose (6.1a) with a (4.46) move and wait
    until it has arrived: used when the object is not (well enough) in view from the
    start state. Returns what was done, for the result file."""
    with obs.lock:
        q_now = np.asarray(obs.state[1].q)
    t_start = obs.sim_time() + args.plan_lead
    log.info("object not usable from the start pose (%s): moving to the observation pose",
             why)
    _, move = bus.query(topics.MOVE_REQUEST, MoveRequest(
        request_id=f"{run_id}-observe", q0=q_now, q_goal=OBSERVATION_POSE, t_start=t_start),
        timeout=args.plan_timeout)
    if not move.ok:
        raise LaunchError(f"the observation move failed ({move.failure.problem}): "
                          f"{move.failure.reason}")
    t_start = min(seg.t_start for seg in move.segments)  # later if the solve was late
    t_end = max(seg.t_start + seg.duration for seg in move.segments)
    _wait(lambda: obs.sim_time() > t_end + args.settle, args.execute_timeout,
          "the end of the observation move", abort=lost)
    return {"reason": why, "t_start": t_start, "duration": t_end - t_start,
            "q_goal_deg": np.rad2deg(OBSERVATION_POSE).tolist()}


def observe_and_plan(bus: Bus, obs: Observer, args: argparse.Namespace, run_id: str,
                     result: dict, lost):
    """Observe until the estimate is valid, then plan. When there is no valid estimate
    within ``--look-after`` [s sim] or the planner finds the object outside the image at
    the start pose ((4.44e) infeasible at k = 0), move to the observation pose first
    (beyond the thesis, which assumes the object in view) and observe and plan again."""
    def _estimate_by(t_sim: float) -> bool:
        return _valid_estimate_after(obs, 0.0) or obs.sim_time() > t_sim

    _wait(lambda: _estimate_by(args.look_after), args.observe_timeout,
          "a valid object estimate or the end of the look window", abort=lost)
    why = None
    with obs.lock:
        at_observation_pose = bool(np.all(np.abs(np.asarray(obs.state[1].q)
                                                 - OBSERVATION_POSE) < 0.01))
    if not _valid_estimate_after(obs, 0.0) and at_observation_pose:
        _wait(lambda: _valid_estimate_after(obs, 0.0), args.observe_timeout,
              "a valid object estimate", abort=lost)
    if not _valid_estimate_after(obs, 0.0):
        why = f"no valid estimate within {args.look_after:g} s"
    else:
        plan, H_est, t_plan = request_plan(bus, obs, args, run_id, result)
        if plan.ok or plan.failure.problem != "4.44":
            return _checked(plan, H_est, t_plan, obs)
        why = f"planner: {plan.failure.reason}"
    if args.no_observation_move:
        raise LaunchError(f"object not usable from the start pose ({why}) and "
                          "--no-observation-move is set")
    result["observation_move"] = move_to_observe(bus, obs, args, run_id, why, lost)
    t_arrived = obs.sim_time()
    _wait(lambda: _valid_estimate_after(obs, t_arrived), args.observe_timeout,
          "a valid object estimate at the observation pose", abort=lost)
    return _checked(*request_plan(bus, obs, args, run_id, result), obs)


def _checked(plan, H_est: np.ndarray, t_requested: float, obs: Observer):
    if not plan.ok:
        raise LaunchError(f"planner failed at ({plan.failure.problem}): {plan.failure.reason}")
    # the planner starts a late plan later than requested (the arm waits at rest)
    t_plan = min(seg.t_start for seg in plan.segments)
    if t_plan > t_requested + 1e-9:
        log.info("the plan starts at %.2f s instead of %.2f s (solving took longer than "
                 "--plan-lead)", t_plan, t_requested)
    if obs.sim_time() > t_plan:
        raise LaunchError(f"the plan arrived at sim time {obs.sim_time():.2f} s, after "
                          f"its start {t_plan:.2f} s: raise --plan-lead")
    return plan, H_est


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--q0", choices=("a", "b"), default="a", help="start state (6.1a)/(6.1b)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--seed", type=int, default=0, help="object pose seed (6.3)")
    group.add_argument("--object", type=parse_object, default=None,
                       help="x,y,z [m],alpha,beta,gamma [deg] as in (6.3)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--camera-scale", type=float, default=1.0)
    p.add_argument("--camera-rate", type=float, default=10.0, help="[Hz sim time]")
    p.add_argument("--out", default="runs", help="folder of the run folders")
    p.add_argument("--result", default=None, help="result file (default runs/<id>/result.json)")
    p.add_argument("--startup-timeout", type=float, default=120.0, help="[s wall]")
    p.add_argument("--observe-timeout", type=float, default=60.0, help="[s wall]")
    p.add_argument("--plan-timeout", type=float, default=60.0, help="[s wall]")
    p.add_argument("--execute-timeout", type=float, default=300.0, help="[s wall]")
    p.add_argument("--no-rrd", action="store_true", help="do not write a Rerun recording")
    p.add_argument("--rrd", default=None, help="the merged recording (default "
                   "runs/<id>/run.rrd)")
    p.add_argument("--viewer", action="store_true",
                   help="stream the recording live to a Rerun viewer (spawned; headless "
                        "machines get a gRPC server to `rerun --connect` to)")
    p.add_argument("--plan-lead", type=float, default=3.0,
                   help="[s sim] the plan starts this long after it was requested")
    p.add_argument("--look-after", type=float, default=2.0,
                   help="[s sim] without a valid estimate by then, move to the observation "
                        "pose (6.1a)")
    p.add_argument("--no-observation-move", action="store_true",
                   help="fail instead of moving to the observation pose (thesis behaviour)")
    p.add_argument("--settle", type=float, default=0.5, help="[s sim] after the plan's end")
    p.add_argument("--inject", nargs="+", type=parse_inject, default=[], metavar="FAULT@T",
                   help="faults at episode sim times, KIND[:ARG]@T0[-T1], e.g. "
                        "kill:vision@4.0 drop:0.5@3-6 (kinds: "
                        f"{', '.join(KINDS)}; see common/faults.py)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s launch %(message)s")
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        result = run(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    path = Path(args.result) if args.result else Path(args.out) / result["run_id"] / "result.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(summary(result, path))
    return 0 if result.get("success") else 1


def _fmt(value, spec: str = ".2f", unit: str = "") -> str:
    return "-" if value is None else f"{value:{spec}}{unit}"


def summary(result: dict, path: Path) -> str:
    """The one-screen summary ``make run`` prints."""
    r = result
    est = r.get("estimate_error_at_grasp") or {}
    upd = r.get("online_update_wall_ms") or {}
    restarts = {k: v for k, v in (r.get("restarts") or {}).items() if v}
    lines = [
        f"grasp {'SUCCEEDED' if r.get('success') else 'FAILED'}"
        + (f": {r['reason']}" if r.get("reason") else ""),
        f"  start (6.1{r.get('q0')}), seed {r.get('seed')}, {r.get('mode')}, "
        f"camera scale {r.get('camera_scale')}"
        + (", observation move first" if r.get("observation_move") else ""),
        f"  lifted {_fmt(r.get('lift_height_m'), '.3f', ' m')}, held between the fingers: "
        f"{r.get('held_between_fingers')}",
        f"  T1 / T2 / T3 = {_fmt(r.get('T1'))} / {_fmt(r.get('T2'))} / {_fmt(r.get('T3'))} s,"
        f" offline plan {_fmt(r.get('offline_plan_wall_s'), '.2f', ' s')} wall",
        f"  |G - g| at finger closing {_fmt(r.get('grasp_point_error_mm'), '.2f', ' mm')}; "
        f"estimate error {_fmt(est.get('translation_mm'), '.2f', ' mm')} / "
        f"{_fmt(est.get('rotation_deg'), '.2f', ' deg')}",
        f"  {r.get('n_kf_updates')} Kalman updates, {r.get('n_traj_updates')} trajectory "
        f"updates (median {_fmt(upd.get('median'), '.1f', ' ms')}, p95 "
        f"{_fmt(upd.get('p95'), '.1f', ' ms')})",
        f"  deadline misses {r.get('deadline_misses')}, unsafe commands "
        f"{r.get('unsafe_commands')}, restarts {restarts or 'none'}, faults "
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


if __name__ == "__main__":
    sys.exit(main())
