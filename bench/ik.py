"""Bench of the closed-form IK (models.ik) against the damped-least-squares IK.

    python -m bench.ik --n 10000 --seed 1 --json bench/results/ik.json

Targets: poses of ``--frame`` (default the hand) by pinocchio forward kinematics of
joint vectors drawn uniformly inside the limits (Table A.8), so every target is
reachable. A solution succeeds when its pose error (pinocchio FK) is <= 1e-9 m in
position and <= 1e-9 rad in rotation (|log3|) and every joint is inside its limit.

Per target, one after the other (the same load for all): ``models.ik.solve`` without
q_ref and with q_ref = a random joint vector inside the limits (``--reps`` calls each),
then ``services.planner.ik.solve_hand_ik`` (tol 1e-10, so that it returns only at a
6-D error < 1e-9; other settings its defaults) from that same random vector with no
extra seeds ("dls_1"), and, when that fails, from up to 63 more random vectors until
the first success ("dls_64"; its time includes the dls_1 attempt). Times are wall
(``time.perf_counter_ns``) and CPU time of the thread (``time.thread_time_ns``, less
sensitive to other load), in microseconds.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from bench.report import emit
from models import ik
from models.params import LIMITS
from models.robot import Robot
from services.planner.errors import IKError
from services.planner.ik import solve_hand_ik

Q_MAX = np.asarray(LIMITS.q_max)
POS_TOL = 1e-9  # [m]
ROT_TOL = 1e-9  # [rad]
DLS_TOL = 1e-10  # solve_hand_ik returns at |e| < 10 tol = 1e-9
DLS_SEEDS = 64


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "n": int(a.size)}


def _check(robot: Robot, q: np.ndarray, target: np.ndarray, frame: str
           ) -> tuple[bool, float, float]:
    """(success, position error [m], rotation error [rad]) of solution q."""
    H = robot.fk(q, frame)
    pos = float(np.linalg.norm(H[:3, 3] - target[:3, 3]))
    rot = float(np.linalg.norm(pin.log3(target[:3, :3] @ H[:3, :3].T)))
    return pos <= POS_TOL and rot <= ROT_TOL and bool(np.all(np.abs(q) <= Q_MAX)), pos, rot


class _Result:
    """Success count, worst errors and times of one method."""

    def __init__(self) -> None:
        self.ok = 0
        self.n = 0
        self.wall_us: list[float] = []
        self.cpu_us: list[float] = []
        self.pos_err = 0.0
        self.rot_err = 0.0

    def record(self, robot: Robot, q: np.ndarray | None, target: np.ndarray,
               frame: str) -> bool:
        """Count solution q (None: none found) of target; True if it succeeds."""
        self.n += 1
        if q is None:
            return False
        good, pos, rot = _check(robot, q, target, frame)
        self.pos_err, self.rot_err = max(self.pos_err, pos), max(self.rot_err, rot)
        self.ok += good
        return good

    def summary(self) -> dict[str, object]:
        return {"solved": self.ok, "targets": self.n, "success_rate": self.ok / self.n,
                "max_pos_error_m": self.pos_err, "max_rot_error_rad": self.rot_err,
                "time_us": _stats(self.wall_us), "cpu_time_us": _stats(self.cpu_us)}


def _timed(call, reps: int, result: _Result) -> np.ndarray | None:
    q = None
    for _ in range(reps):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        try:
            q = call()
        except ik.Unreachable:
            q = None
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        result.wall_us.append((t1 - t0) / 1e3)
        result.cpu_us.append((c1 - c0) / 1e3)
    return q


def _dls(robot: Robot, target: np.ndarray, seed: np.ndarray, frame: str) -> np.ndarray | None:
    try:
        return solve_hand_ik(robot, target, seed, frame=frame, tol=DLS_TOL, extra_seeds=0)
    except IKError:
        return None


def run(n: int, seed: int, frame: str = "hand", reps: int = 5,
        n_dls: int | None = None) -> dict[str, object]:
    """The bench; returns the JSON-able result."""
    robot = Robot()
    rng = np.random.default_rng(seed)
    q_true = rng.uniform(-Q_MAX, Q_MAX, size=(n, 7))
    targets = [robot.fk(q, frame) for q in q_true]
    n_dls = n if n_dls is None else min(n_dls, n)
    for target in targets[:50]:  # warm up caches and numpy's dispatch
        ik.solve(target, frame)
    cf_none, cf_ref, dls_1, dls_64 = _Result(), _Result(), _Result(), _Result()
    seeds_used: list[int] = []
    load_before = os.getloadavg()
    t_start = time.perf_counter()
    for i, target in enumerate(targets):
        seeds = np.random.default_rng([seed, i]).uniform(-Q_MAX, Q_MAX, size=(DLS_SEEDS, 7))
        cf_none.record(robot, _timed(lambda t=target: ik.solve(t, frame), reps, cf_none),
                       target, frame)
        q_ref = seeds[0]
        cf_ref.record(robot, _timed(lambda t=target, r=q_ref: ik.solve(t, frame, r), reps,
                                    cf_ref), target, frame)
        if i >= n_dls:
            continue
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        q = _dls(robot, target, seeds[0], frame)
        wall, cpu = time.perf_counter_ns() - t0, time.thread_time_ns() - c0
        good = dls_1.record(robot, q, target, frame)
        dls_1.wall_us.append(wall / 1e3)
        dls_1.cpu_us.append(cpu / 1e3)
        used = 1
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        while not good and used < DLS_SEEDS:  # the success check is part of the search
            q = _dls(robot, target, seeds[used], frame)
            used += 1
            good = q is not None and _check(robot, q, target, frame)[0]
        dls_64.record(robot, q if good else None, target, frame)
        dls_64.wall_us.append((wall + time.perf_counter_ns() - t0) / 1e3)
        dls_64.cpu_us.append((cpu + time.thread_time_ns() - c0) / 1e3)
        seeds_used.append(used)
        if (i + 1) % max(n // 20, 1) == 0:
            sys.stderr.write(f"\r{i + 1}/{n} targets, {time.perf_counter() - t_start:.0f} s ")
    sys.stderr.write("\n")
    feasible_us = []
    for target in targets[: min(n, 1000)]:
        t0 = time.perf_counter_ns()
        ik.feasible_arm_angles(target, frame)
        feasible_us.append((time.perf_counter_ns() - t0) / 1e3)
    out = {
        "command": f"python -m bench.ik --n {n} --seed {seed} --frame {frame} --reps {reps}"
                   + (f" --dls-n {n_dls}" if n_dls != n else ""),
        "targets": n, "frame": frame, "solve_calls_per_target": reps,
        "success": f"pose error <= {POS_TOL} m and {ROT_TOL} rad (pinocchio FK), |q| <= q_max",
        "closed_form_solve": cf_none.summary(),
        "closed_form_solve_q_ref": cf_ref.summary(),
        "dls_1_seed": dls_1.summary(),
        "dls_64_seeds": {**dls_64.summary(), "seeds_used": _stats(seeds_used)},
        "feasible_arm_angles_time_us": _stats(feasible_us),
        "load_average_1_5_15": {"before": list(load_before), "after": list(os.getloadavg())},
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "cpus": os.cpu_count(), "platform": platform.platform()},
        "wall_s": time.perf_counter() - t_start,
    }
    for key, res in (("dls_1_seed", dls_1), ("dls_64_seeds", dls_64)):
        out[f"speedup_median_vs_{key}"] = {
            "wall": float(np.median(res.wall_us) / np.median(cf_none.wall_us)),
            "cpu": float(np.median(res.cpu_us) / np.median(cf_none.cpu_us))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="number of targets")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frame", default="hand", choices=ik.FRAMES)
    ap.add_argument("--reps", type=int, default=5, help="timed solve calls per target")
    ap.add_argument("--dls-n", type=int, default=None,
                    help="run the DLS IK on the first N targets only (default: all)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    emit(run(args.n, args.seed, args.frame, args.reps, args.dls_n), args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
