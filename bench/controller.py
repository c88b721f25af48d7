"""Controller compute per 1 kHz tick (median, p99), in one process.

``python -m bench.controller --json PATH [--ticks N] [--repeats R]``

Times ``ControllerCore.on_joint_state`` (reference evaluation, computed torque (5.2)
with D(q), g(q) from pinocchio, safety checks, finger PI every 20 ms) along a tracked
3 s plan with measured states from the lockstep sim. Target: p99 <= 200 us.
Also reported: the same ticks in CPU time of the thread (``tick_cpu_us``: what the
tick costs when other work shares the cores and preempts it) and the load average.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from bench.report import emit
from models import grasp_object
from models.params import SCENARIO
from models.robot import Robot
from services.controller.core import ControllerCore
from services.sim.core import SimConfig, SimCore
from tests.controller_plans import joint_move_plan


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--ticks", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    robot = Robot()
    q0 = np.asarray(SCENARIO.q0_a)
    q1 = q0 + np.deg2rad([20.0, 15.0, -10.0, 20.0, 15.0, -20.0, 30.0])
    sim = SimCore(SimConfig())
    load_before = os.getloadavg()
    samples: list[float] = []
    cpu: list[float] = []  # the same ticks in CPU time of this thread [us]
    for _ in range(args.repeats):
        sim.reset(q0, grasp_object.random_object_pose(0))
        core = ControllerCore(robot)
        core.set_plan(joint_move_plan(q0, q1, 0.0, args.ticks * 1e-3))
        for _ in range(args.ticks):
            s = sim.arm_state()
            c0, t0 = time.thread_time(), time.perf_counter()
            cmd = core.on_joint_state(sim.time, s.q, s.qd, s.q_h)
            samples.append((time.perf_counter() - t0) * 1e6)
            cpu.append((time.thread_time() - c0) * 1e6)
            sim.command_torque(cmd.tau, sim.step_index)
            sim.step()
    sim.close()
    a = np.asarray(samples)
    result = {"benchmark": "controller_tick", "ticks": int(a.size),
              "tick_us": {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
                          "max": float(a.max())},
              "tick_cpu_us": {"median": float(np.median(cpu)),
                              "p99": float(np.percentile(cpu, 99)), "max": float(np.max(cpu))},
              "load_average_1_5_15": {"before": list(load_before),
                                      "after": list(os.getloadavg())}}
    emit(result, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
