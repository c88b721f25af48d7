"""Start and supervise the dyngrasp stack, run one grasp, evaluate it, write the result.

``python launch.py [--q0 a|b] [--seed N | --object x,y,z,alpha,beta,gamma]
[--mode lockstep|realtime] [--camera-scale S] [--result PATH] [--inject FAULT@T ...]``

Every service runs as its own OS process (``common.supervisor``) in one Zenoh namespace;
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
import signal
import socket
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.bus import Bus, BusConfig, QueryError
from common.convert import matrix_from_pose, pose_from_matrix
from common.supervisor import ServiceSpec, Supervisor
from models import grasp_object
from models.rotations import rotation_angle_between
from schemas import topics
from schemas.planning import PlanOptions, PlanRequest
from schemas.system import EpisodeResetRequest

log = logging.getLogger("launch")
LIFT_SUCCESS = 0.05  # [m] lift above the support that counts as success
FINGERTIPS = {"sdh2_finger_1_distal_link", "sdh2_finger_3_distal_link"}
SERVICES = ("sim", "vision", "estimator", "planner", "controller")


class LaunchError(Exception):
    """The run could not be carried out (a service did not come up, a query failed)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_table(run_id: str, port: int, args: argparse.Namespace) -> list[ServiceSpec]:
    """The services of one run, as data."""
    # every service also listens on an OS-chosen loopback port, so that Zenoh's gossip
    # can connect the peers to each other directly (one hop), not only to launch.py
    common = ("--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}",
              "--listen", "tcp/127.0.0.1:0")
    sim = (*common, "--mode", args.mode, "--camera-scale", str(args.camera_scale),
           "--camera-rate", str(args.camera_rate))
    return [
        ServiceSpec("sim", "services.sim", sim),
        ServiceSpec("vision", "services.vision", common),
        ServiceSpec("estimator", "services.estimator", common),
        ServiceSpec("planner", "services.planner", common),
        ServiceSpec("controller", "services.controller", common),
    ]


@dataclass
class Observer:
    """What launch.py watches on the bus (truth only for evaluation, never fed back)."""

    statuses: dict[str, object] = field(default_factory=dict)
    estimate: tuple[float, bool, object] | None = None  # (stamp, valid, msg)
    state: tuple[float, object] | None = None
    truth: tuple[float, object] | None = None
    first_truth: object | None = None
    kf_updates: int = 0
    traj_updates: list[float] = field(default_factory=list)
    estimate_log: list[tuple[float, np.ndarray]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def attach(self, bus: Bus) -> None:
        bus.subscribe(topics.STATUS, self._on_status)
        bus.subscribe(topics.OBJECT_POSE, self._on_estimate)
        bus.subscribe(topics.JOINT_STATE, self._on_state)
        bus.subscribe(topics.TRUTH, self._on_truth)
        bus.subscribe(topics.UPDATE, lambda env, _m: self.traj_updates.append(env.stamp))

    def _on_status(self, _env, msg) -> None:
        with self.lock:
            self.statuses[msg.service] = msg

    def _on_estimate(self, env, msg) -> None:
        with self.lock:
            self.estimate = (env.stamp, env.valid, msg)

    def _on_state(self, env, msg) -> None:
        with self.lock:
            self.state = (env.stamp, msg)

    def _on_truth(self, env, msg) -> None:
        with self.lock:
            self.truth = (env.stamp, msg)
            if self.first_truth is None:
                self.first_truth = msg

    def sim_time(self) -> float:
        with self.lock:
            return -1.0 if self.state is None else self.state[0]


def _wait(predicate, timeout: float, what: str, period: float = 0.05) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise LaunchError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(period)


def parse_object(text: str) -> np.ndarray:
    """'x,y,z,alpha,beta,gamma' (m, deg as in (6.3)) -> H_0^o."""
    vals = [float(v) for v in text.split(",")]
    if len(vals) != 6:
        raise argparse.ArgumentTypeError("--object needs x,y,z,alpha,beta,gamma")
    a, b, g = np.deg2rad(vals[3:])
    return grasp_object.transform_object_to_base(vals[:3], a, b, g)


def evaluate(obs: Observer, estimate_at_plan: np.ndarray | None) -> dict:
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
    if estimate_at_plan is not None:
        out["estimate_error_at_plan"] = {
            "translation_mm": float(np.linalg.norm(estimate_at_plan[:3, 3] - H_start[:3, 3])
                                    * 1e3),
            "rotation_deg": float(np.rad2deg(rotation_angle_between(
                estimate_at_plan[:3, :3], H_start[:3, :3]))),
        }
    return out


def run(args: argparse.Namespace) -> dict:
    """One episode; returns the result dictionary."""
    run_id = f"run-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:4]}"
    run_dir = Path(args.out) / run_id if args.result is None else Path(args.result).parent
    run_dir.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    result: dict = {"run_id": run_id, "mode": args.mode, "q0": args.q0, "seed": args.seed,
                    "camera_scale": args.camera_scale, "success": False}
    sup = Supervisor(process_table(run_id, port, args), run_dir / "logs")
    obs = Observer()
    t_wall0 = time.monotonic()
    with Bus(BusConfig.loopback(run_id, "launch", listen_port=port)) as bus:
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
            with obs.lock:
                obs.first_truth = None
                obs.estimate = None
            _wait(lambda: obs.estimate is not None and obs.estimate[1]
                  and obs.sim_time() > 0.0, args.observe_timeout, "a valid object estimate")
            with obs.lock:
                stamp, _, est = obs.estimate
                q_now = np.asarray(obs.state[1].q)
            H_est = matrix_from_pose(est.pose_obj_in_base)
            t_req = time.monotonic()
            t_plan = obs.sim_time() + args.plan_lead
            _, plan = bus.query(topics.PLAN_REQUEST, PlanRequest(
                request_id=run_id, q0=q_now, pose_obj_in_base=est.pose_obj_in_base,
                t_start=t_plan, options=PlanOptions(start_state=args.q0)),
                timeout=args.plan_timeout)
            result["offline_plan_wall_s"] = time.monotonic() - t_req
            if not plan.ok:
                raise LaunchError(f"planner failed at ({plan.failure.problem}): "
                                  f"{plan.failure.reason}")
            durations = {s.name: s.duration for s in plan.segments}
            result.update({"T1": durations.get("approach"), "T2": durations.get("grasp"),
                           "T3": durations.get("retreat")})
            if obs.sim_time() > t_plan:
                raise LaunchError(f"the plan arrived at sim time {obs.sim_time():.2f} s, after "
                                  f"its start {t_plan:.2f} s: raise --plan-lead")
            # the planner published the plan to the controller itself (planner/plan)
            t_end = max(s.t_start + s.duration for s in plan.segments)
            log.info("plan received (%.2f s wall), executing until t = %.2f s",
                     result["offline_plan_wall_s"], t_end)
            _wait(lambda: obs.sim_time() > t_end + args.settle, args.execute_timeout,
                  "the end of the plan")
            time.sleep(0.3)
            result.update(evaluate(obs, H_est))
        except (LaunchError, QueryError) as exc:
            result["reason"] = str(exc)
            log.error("%s", exc)
        finally:
            with obs.lock:
                statuses = {k: v.model_dump() for k, v in obs.statuses.items()}
            result["restarts"] = sup.restarts()
            result["n_traj_updates"] = len(obs.traj_updates)
            result["wall_s"] = time.monotonic() - t_wall0
            est_counters = statuses.get("estimator", {}).get("counters", {})
            result["n_kf_updates"] = est_counters.get("accepted")
            sim_counters = statuses.get("sim", {}).get("counters", {})
            result["deadline_misses"] = sim_counters.get("deadline_misses")
            result["service_counters"] = {k: v.get("counters", {}) for k, v in statuses.items()}
            sup.stop()
    return result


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
    p.add_argument("--plan-lead", type=float, default=3.0,
                   help="[s sim] the plan starts this long after it was requested")
    p.add_argument("--settle", type=float, default=0.5, help="[s sim] after the plan's end")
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
    print(json.dumps({k: result.get(k) for k in ("success", "lift_height_m", "T1", "T2", "T3",
                                                 "offline_plan_wall_s", "wall_s", "reason")},
                     indent=2, default=str))
    print(f"result: {path}")
    return 0 if result.get("success") else 1


if __name__ == "__main__":
    sys.exit(main())
