"""Lockstep throughput of the simulation node with a mocked controller in another process.

``python -m bench.sim --json PATH [--steps N] [--repeats R]``

The sim node runs in this process (camera off); a mock controller process answers every
joint state with the model's gravity torque over Zenoh on loopback. Each repetition
times N lockstep steps; the figure is steps per wall second (target >= 1000, i.e.
real-time factor >= 1 without the camera). Prints and writes a JSON summary.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from bench.report import emit
from common.bus import Bus, BusConfig
from models.params import TIME_STEP
from schemas import topics
from schemas.robot import JointTorqueCommand
from services.sim.core import SimConfig, SimCore
from services.sim.node import NodeConfig, SimNode


def _controller(run_id: str, port: int) -> None:
    """The mock controller process: gravity torque for every joint state."""
    from models.robot import Robot

    robot = Robot()
    with Bus(BusConfig.loopback(run_id, "controller", connect_ports=(port,))) as bus:
        pub = bus.publisher(topics.TORQUE)

        def on_state(env, msg) -> None:
            tau = robot.gravity(np.asarray(msg.q))
            pub.put(JointTorqueCommand(tau=tau, step=int(round(env.stamp / TIME_STEP))),
                    stamp=env.stamp)

        bus.subscribe(topics.JOINT_STATE, on_state)
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        sys.stdin.read()  # run until the parent closes stdin


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "min": float(a.min()), "max": float(a.max())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--role", choices=("sim", "controller"), default="sim")
    p.add_argument("--run-id", default=None)
    p.add_argument("--port", type=int, default=None)
    args = p.parse_args(argv)
    if args.role == "controller":
        _controller(args.run_id, args.port)
        return 0

    run_id, port = f"bench-{uuid.uuid4().hex[:8]}", _free_port()
    core = SimCore(SimConfig())
    with Bus(BusConfig.loopback(run_id, "sim", listen_port=port)) as bus:
        node = SimNode(bus, core, NodeConfig(camera_rate=0.0, lockstep_deadline=0.1))
        child = subprocess.Popen(
            [sys.executable, "-m", "bench.sim", "--role", "controller", "--run-id", run_id,
             "--port", str(port)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            node._pub_state.wait_for_subscribers(10.0)
            time.sleep(0.5)
            node.run(max_steps=200)  # warm-up
            rates, misses = [], []
            for _ in range(args.repeats):
                m0 = node.counters["deadline_misses"]
                t0 = time.perf_counter()
                node.run(max_steps=args.steps)
                rates.append(args.steps / (time.perf_counter() - t0))
                misses.append(node.counters["deadline_misses"] - m0)
        finally:
            child.stdin.close()
            child.wait(10)
    core.close()
    result = {
        "benchmark": "sim_lockstep",
        "steps_per_repeat": args.steps,
        "repeats": args.repeats,
        "steps_per_second": _stats(rates),
        "real_time_factor_median": float(np.median(rates)) * TIME_STEP,
        "deadline_misses": misses,
        "camera": "off",
    }
    emit(result, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
