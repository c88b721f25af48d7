"""One run: start the stack, carry out one episode, judge it, report, stop the stack.

Every service runs as its own OS process (``launcher.supervisor``) in one Zenoh
namespace; the launcher's session listens on a loopback port that all services connect
to. The task: reset the episode -> observe until the estimate is valid -> offline plan
query -> execute (the controller tracks the plan; the planner streams online updates
when it has them) -> evaluate against the sim's truth.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
import uuid
from pathlib import Path

from common.bus import Bus, BusConfig, BusError, QueryError, stack_deployment
from common.recording import Recorder
from launcher.episode import execute, observe_and_plan, reset_episode, wait_for_services
from launcher.errors import LaunchError
from launcher.evaluation import judge_episode, plan_durations, realism_block, run_counters
from launcher.fault_injector import FaultInjector
from launcher.message_log import MessageRecorder
from launcher.motion_eval import apply_end_of_path, motion_block
from launcher.observer import Observer
from launcher.processes import (
    SERVICES,
    free_port,
    motion_model,
    plan_lead,
    process_table,
    sync_on,
    track_motion,
)
from launcher.profile import profile_name, realism_profile
from launcher.report import write_report
from launcher.scheduling import SchedulingPolicy, parse_pins, realtime_policy
from launcher.supervisor import Supervisor
from launcher.sync_episode import (
    LaunchProgress,
    halt_after,
    observe_and_plan_in_order,
    wait_until_quiet,
)
from launcher.viewer import has_display, start_viewer, stop_viewer
from models.grasp_object import random_object_pose
from models.robot import Robot

log = logging.getLogger(__name__)


def scheduling_policy(args: argparse.Namespace) -> SchedulingPolicy | None:
    """realtime: the loop's processes at a higher priority (``--priority off``: not)
    and ``--pin``'s CPU sets; lockstep: only ``--pin``'s."""
    pin = getattr(args, "pin", None)
    pins = parse_pins(pin) if isinstance(pin, str) else dict(pin or {})
    if args.mode == "realtime":
        return realtime_policy(pins, raise_priority=getattr(args, "priority", "auto") != "off")
    return SchedulingPolicy(cpus=pins) if pins else None


def write_process_table(path: Path, table) -> None:
    """The services' command lines, for ``python -m replay`` (issue 19)."""
    path.write_text(json.dumps([{"name": spec.name, "module": spec.module,
                                 "args": list(spec.args)} for spec in table], indent=1))


def run(args: argparse.Namespace) -> dict:
    """One episode with the options of the command line; returns the result dictionary."""
    run_id = f"run-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:4]}"
    run_dir = Path(args.out) / run_id if args.result is None else Path(args.result).parent
    run_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    result: dict = {"run_id": run_id, "mode": args.mode, "q0": args.q0, "seed": args.seed,
                    "camera_scale": args.camera_scale, "success": False}
    args.realism = realism_profile(args)
    args.plan_lead = plan_lead(args)
    result["plan_lead_s"] = args.plan_lead
    result["realism"] = realism_block(args.realism, profile_name(args.realism), args.seed)
    args.rrd_dir = None if args.no_rrd else run_dir / "rrd"
    viewer, args.viewer_url = None, None
    if getattr(args, "viewer", False) and args.rrd_dir is not None:
        viewer, args.viewer_url = start_viewer(free_port())
    table = process_table(run_id, port, args)
    write_process_table(run_dir / "services.json", table)
    sup = Supervisor(table, run_dir / "logs", scheduling=scheduling_policy(args))
    rec = Recorder("launch", args.rrd_dir, run_id, args.viewer_url)
    robot = Robot()
    sync = sync_on(args)
    obs = Observer(rec=rec if rec.enabled else None, robot=robot, ordered=sync)
    t_wall0 = time.monotonic()
    faults = FaultInjector(list(getattr(args, "inject", None) or []), sup, obs, t_wall0)

    deployment = stack_deployment(run_id) if getattr(args, "access_control", True) else None
    with Bus(BusConfig.loopback(run_id, "launch", listen_port=port,
                                **({} if deployment is None
                                   else deployment.router_options("launch")))) as bus:
        obs.attach(bus)
        messages = (None if getattr(args, "no_message_log", False) else MessageRecorder(
            bus.session, bus.key(""), run_dir / "messages.dgrec",
            images=getattr(args, "record_images", False)))
        if messages is not None:
            bus.query_tap = messages.record
        sup.start()
        try:
            wait_for_services(obs, args.startup_timeout)
            log.info("all services up after %.1f s", time.monotonic() - t_wall0)
            reset_episode(bus, obs, args)
            faults.start()  # fault times are sim times of this episode
            if sync:
                progress = LaunchProgress(bus, obs.episode or 0)
                plan, H_est = observe_and_plan_in_order(bus, obs, args, run_id, result,
                                                        faults.lost, progress)
                t_halt = halt_after(bus, plan, args, progress.episode)
            else:
                plan, H_est = observe_and_plan(bus, obs, args, run_id, result, faults.lost)
            result.update(plan_durations(plan))
            execute(obs, plan, args, result["offline_plan_wall_s"], faults.lost)
            if sync:
                wait_until_quiet(obs, SERVICES, t_halt, args.execute_timeout, faults.lost)
            result.update(judge_episode(obs, robot, plan, H_est, faults.injected))
            if getattr(args, "motion", "still") != "still":  # issue 17
                t_est = result["plan_estimate_stamp_s"]  # the executed plan's estimate
                H_meet = (args.object if args.object is not None
                          else random_object_pose(int(args.seed)))  # the sim's reset pose
                result["motion"] = motion_block(args.motion, args.seed, H_meet, plan, obs,
                                                H_est, t_est)
                result["motion"]["estimator_model"] = (motion_model(args)
                                                       if track_motion(args) else "still")
                apply_end_of_path(result)
        except (LaunchError, QueryError, BusError) as exc:
            result["reason"] = str(exc)
            log.error("%s", exc)
        finally:
            faults.stop()
            result.update(run_counters(obs, sup, faults, t_wall0, args.mode, sync))
            result["scheduling"] = sup.scheduling_report()
            sup.stop()
            result["alive_after_stop"] = [n for n, a in sup.alive().items() if a]
            if messages is not None:
                messages.close()
                result["message_log"] = {"path": str(messages.path), **messages.counters}
    write_report(run_dir, obs, rec, robot, result, args.rrd)
    if viewer is not None:
        result["viewer_url"] = args.viewer_url
        if not has_display():
            stop_viewer(viewer)  # a headless server holds no window the user looks at
    return result
