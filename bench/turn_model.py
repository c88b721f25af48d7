"""The moving object's filter: constant velocity against constant turn (issue 17).

``python -m bench.turn_model --n N --seed S --json PATH``

Each episode: a seeded object pose of the Monte-Carlo region (6.3) as the meeting pose,
a seeded task of ``models.motion`` (the sim's own: ``episode_task``) that carries the
object there, the arm still at start state (6.1a) (joint states at 1 kHz), and
synthetic vision: the true H_c^o with vision-like noise (position in the camera frame
sigma = 1, 1, 3 mm, rotation 0.3 deg per axis), at ``--rate`` Hz, arriving 50-150 ms
after exposure and applied at its exposure stamp (as ``bench.estimator``). The filter is
the estimator service's, built from its own command line (``--motion-model M
--planar-motion``, as launch.py starts it), for M = constant_velocity and
constant_turn on the same measurements.

Figures, from 2 s after the first measurement (the velocity settled) every 0.1 s until
the end of the episode or of the path: the error of the pose predicted 1 s ahead
(``models.prediction.predict_pose`` with the estimate's turn rate) against the truth
then, the velocity error, and the turn rate against the task's (v / r on an arc).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from bench.estimator import _noisy, _stats
from bench.report import emit
from models import grasp_object
from models.motion import MotionTask, episode_task
from models.params import SCENARIO
from models.prediction import predict_pose
from models.robot import Robot
from services.estimator.__main__ import filter_config, parser
from services.estimator.ekf import ObjectPoseFilter

DT = 1e-3  # [s]
AHEAD_S = 1.0  # [s] the prediction horizon of the figures (bench.dynamic's)
SETTLE_S = 2.0  # [s] after the first measurement, before the figures start
MODELS = ("constant_velocity", "constant_turn")
TASKS = ("linear:0.05", "circular:0.03", "turntable:0.10", "sinusoid:0.01",
         "vary:0.05-0.03", "linear:0.20")


def _filter(model: str, robot: Robot, extra: tuple[str, ...] = ()) -> ObjectPoseFilter:
    args = parser().parse_args(["--run-id", "bench", "--motion-model", model,
                                "--planar-motion", *extra])
    return ObjectPoseFilter(filter_config(args), robot)


def episode(robot: Robot, spec: str, seed: int, duration: float, rate: float,
            turn_args: tuple[str, ...] = ()) -> dict[str, dict[str, list[float]]]:
    """One task, both models on the same measurements: per model the samples of the
    1 s prediction error [m], the velocity error [m/s], the turn-rate error [rad/s]."""
    rng = np.random.default_rng(seed)
    H_meet = grasp_object.random_object_pose(seed)
    task = episode_task(spec, seed, H_meet)
    H_start = task.start_transform(H_meet)
    q = np.asarray(SCENARIO.q0_a, dtype=float)
    qd = np.zeros(7)
    H_0c = robot.fk(q, "camera")

    def truth(t: float) -> np.ndarray:
        return task.displacement(t, H_start[:2, 3]) @ H_start

    filters = {m: _filter(m, robot, turn_args if m == "constant_turn" else ())
               for m in MODELS}
    out = {m: {"prediction_m": [], "velocity_mps": [], "turn_rate_radps": []} for m in MODELS}
    every = int(round(1.0 / (rate * DT)))
    queue: list[tuple[float, float, np.ndarray]] = []  # (arrival, stamp, H_c^o)
    first: float | None = None
    end = min(duration, task.end_time() - AHEAD_S)
    for k in range(int(duration / DT) + 1):
        t = k * DT
        for f in filters.values():
            f.on_joint_state(t, q, qd)
        if k % every == 0:
            queue.append((t + rng.uniform(0.05, 0.15), t,
                          _noisy(np.linalg.inv(H_0c) @ truth(t), rng)))
        while queue and queue[0][0] <= t:
            _, stamp, H_meas = queue.pop(0)
            for f in filters.values():
                f.on_measurement(stamp, H_meas)
            first = stamp if first is None else first
        if k in (2000, 3000):  # the turn-rate estimate at 2 s and 3 s (plan_timing's)
            est = filters["constant_turn"].estimate(t)
            out["constant_turn"][f"turn_rate_at_{k // 1000}s_radps"] = [
                abs(est.turn_rate) if est is not None and est.turn_rate is not None
                else float("nan")]
        if first is None or t < first + SETTLE_S or t > end or k % 100:
            continue
        v_true, _ = task.velocity(t)
        turn_true = _turn_rate(task, t)
        for m, f in filters.items():
            est = f.estimate(t)
            if est is None or est.linear_velocity is None:
                continue
            turn = est.turn_rate or 0.0
            H_pred, _ = predict_pose(est.transform_object_to_base, est.linear_velocity,
                                     est.angular_velocity, np.zeros((12, 12)), AHEAD_S,
                                     turn_rate=turn)
            out[m]["prediction_m"].append(
                float(np.linalg.norm(H_pred[:3, 3] - truth(t + AHEAD_S)[:3, 3])))
            out[m]["velocity_mps"].append(
                float(np.linalg.norm(est.linear_velocity[:2] - v_true)))
            out[m]["turn_rate_radps"].append(abs(turn - turn_true))
    return out


def _turn_rate(task: MotionTask, t: float, h: float = 1e-3) -> float:
    """[rad/s] the rate at which the task's velocity turns at t (central difference)."""
    (a, _), (b, _) = task.velocity(t - h), task.velocity(t + h)
    turn = math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b))
    return turn / (2.0 * h)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=5, help="episodes (seeds) per task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=10.0, help="[s] per episode")
    p.add_argument("--rate", type=float, default=10.0, help="[Hz] the camera's")
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--turn-args", default="",
                   help="extra estimator flags for the constant-turn filter only, one string "
                        "(e.g. '--q-linear-acceleration 0.05': launch.py's tracking noise)")
    args = p.parse_args(argv)
    turn_args = tuple(args.turn_args.split())
    robot = Robot()
    result: dict[str, object] = {"n": args.n, "seed": args.seed, "duration_s": args.duration,
                                 "rate_hz": args.rate, "ahead_s": AHEAD_S,
                                 "turn_args": list(turn_args), "tasks": {}}
    print(f"{'task':16} {'model':18} {'pred 1 s med/p95 [mm]':>22} "
          f"{'|v| err med [mm/s]':>19} {'turn err med [rad/s]':>21}")
    for spec in args.tasks:
        acc = {m: {"prediction_m": [], "velocity_mps": [], "turn_rate_radps": []}
               for m in MODELS}
        for i in range(args.n):
            for m, samples in episode(robot, spec, args.seed + i, args.duration,
                                      args.rate, turn_args).items():
                for key, values in samples.items():
                    acc[m].setdefault(key, []).extend(values)
        row = {}
        turn_at = {k: [min(v), max(v)] for k, v in acc["constant_turn"].items()
                   if k.startswith("turn_rate_at_")}
        for m in MODELS:
            pred = _stats(acc[m]["prediction_m"], 1e3)
            vel = _stats(acc[m]["velocity_mps"], 1e3)
            turn = _stats(acc[m]["turn_rate_radps"], 1.0)
            row[m] = {"prediction_error_mm": pred, "velocity_error_mmps": vel,
                      "turn_rate_error_radps": turn}
            print(f"{spec:16} {m:18} {pred['median']:10.2f} / {pred['p95']:7.2f}   "
                  f"{vel['median']:17.2f} {turn['median']:21.4f}")
        row["constant_turn"]["abs_turn_rate_range_radps"] = turn_at
        print(f"{spec:16} |turn rate| of the constant-turn filter [rad/s]: "
              + ", ".join(f"{k[13:15]} {lo:.3f}-{hi:.3f}" for k, (lo, hi) in turn_at.items()))
        result["tasks"][spec] = row  # type: ignore[index]
    emit(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
