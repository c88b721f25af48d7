"""Not a test: an in-process grasp with the realism robot/object physics off and on.

``python -m tests.realism_grasp_probe SEED``: the offline plan for the true object pose
of SEED (start 6.1a, no vision), tracked by ``ControllerCore.from_realism`` on ``SimCore``
in lockstep with the fingers driven, once per profile; prints success (both fingertips
on the object, lifted >= 5 cm, as ``launcher.evaluation``), lift, max tracking error per
segment, torque saturations, unsafe events and the episode's draws as JSON lines (the
numbers of docs/models.md, "Realism profile: robot and object physics").
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from models import grasp_object
from models.params import SCENARIO
from models.realism import Realism
from models.robot import Robot
from models.robot_description import FINGERTIP_LINKS
from services.controller.core import ControllerCore
from services.planner.messages import outcome_to_plan
from services.planner.planner import OfflinePlanner
from services.sim.core import SimConfig, SimCore

T_START = 0.3  # [s sim] the plan's start (the arm is held before it)


def run(realism: Realism, plan, durations, q0: np.ndarray, H: np.ndarray, seed: int,
        robot: Robot) -> dict:
    """One episode of ``plan`` with ``realism`` in the sim and the controller."""
    sim = SimCore(SimConfig(realism=realism, renderer="tiny"))
    core = ControllerCore.from_realism(realism.robot, robot=robot)
    try:
        sim.reset(q0, H, seed=seed)
        core.offer_plan(plan, 0.0, q0, np.zeros(7))
        H0 = sim.truth().transform_object_to_base
        ends = T_START + np.cumsum(durations)
        worst = {"T1": 0.0, "T2": 0.0, "T3": 0.0}
        while sim.time < ends[-1] + 0.5:
            s = sim.arm_state()
            cmd = core.on_joint_state(sim.time, s.q, s.qd, s.q_h)
            sim.command_torque(cmd.tau, sim.step_index)
            if cmd.finger_setpoint is not None:
                sim.command_fingers(cmd.finger_setpoint)
            sim.step()
            if sim.time >= T_START:
                seg = "T1" if sim.time < ends[0] else ("T2" if sim.time < ends[1] else "T3")
                worst[seg] = max(worst[seg], float(np.abs(core.last_tracking_error).max()))
        truth = sim.truth()
        lift = float(truth.transform_object_to_base[2, 3] - H0[2, 3])
        held = set(FINGERTIP_LINKS) <= {c.link for c in truth.contacts}
        return {"success": bool(held and lift >= 0.05), "lift_m": round(lift, 4),
                "held": held, "max_error_mrad": {k: round(v * 1e3, 3) for k, v in worst.items()},
                "torque_saturated": core.counters["torque_saturated"],
                "unsafe": {k: v for k, v in sim.safety.counts.items() if v},
                "draw": sim.episode_draw.to_dict()}
    finally:
        sim.close()


def main(argv: list[str]) -> int:
    seed = int(argv[0]) if argv else 0
    q0, H = np.asarray(SCENARIO.q0_a), grasp_object.random_object_pose(seed)
    t = time.time()
    outcome = OfflinePlanner().plan(H, q0)
    print(json.dumps({"plan": outcome.success, "reason": outcome.reason,
                      "wall_s": round(time.time() - t, 1)}), flush=True)
    if not outcome.success:
        return 1
    plan = outcome_to_plan(outcome, "probe", 1, t_start=T_START)
    ideal = Realism.ideal()
    on = ideal.with_on(*(f"robot.{s}" for s in ideal.robot.SWITCHES), "object.mass",
                       "object.friction")
    robot = Robot()
    for name, realism in (("ideal", ideal), ("robot+object on", on),
                          ("on, rigid joints", on.without("robot.flexible_joints"))):
        t = time.time()
        res = run(realism, plan, outcome.durations, q0, H, seed, robot)
        print(json.dumps({"profile": name, **res, "wall_s": round(time.time() - t, 1)}),
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
