"""Object-pose EKF: timing and accuracy over scripted approach motions.

``python -m bench.estimator --n N --seed S --json PATH``

Each episode: a random object pose of the Monte Carlo region (6.3), the arm moves from
start state (6.1a) by a random joint offset (up to +-20 deg per joint) with a quintic
time law over 4 s (an approach-like motion, camera speed up to ~0.3 m/s); joint states
at 1 kHz with exact qd. Vision is synthetic: the true H_c^o with vision-like noise
(position in the camera frame sigma = 1, 1, 3 mm (depth worst), rotation 0.3 deg per
axis in the object frame), at ``rate`` Hz, arriving ``latency`` (uniform 50-150 ms)
after exposure and applied at its exposure stamp.

Figures: update time (``on_measurement`` incl. the replay of the delayed inputs; a
zero-latency run gives the bare update), prediction time (``on_joint_state`` incl. the
model Jacobian and FK), and translation / rotation errors of the estimate sampled at
100 Hz against the raw measurement errors. Two filter tunings: ``thesis`` (Table A.5)
and ``tuned`` (R from the noise above, Q small: the joint velocities are exact here).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from models import grasp_object
from models.params import SCENARIO
from models.robot import Robot
from models.rotations import matrix_from_quat, quat_from_axis_angle, rotation_angle_between
from services.estimator.ekf import FilterConfig, ObjectPoseFilter

DT = 1e-3  # [s]
DURATION = 4.0  # [s]
SIGMA_POS_CAM = np.array([1e-3, 1e-3, 3e-3])  # [m] x, y, z (depth) in the camera frame
SIGMA_ROT = np.deg2rad(0.3)  # [rad]
CONFIGS = {
    "thesis": FilterConfig(),
    "tuned": FilterConfig(r_diag=(SIGMA_ROT**2,) * 3 + (float(np.mean(SIGMA_POS_CAM**2)),) * 3,
                          q_diag=(1e-6,) * 6),
}


def _quintic(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _noisy(H: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(0.0, SIGMA_ROT, 3)
    out = H.copy()
    out[:3, :3] = H[:3, :3] @ matrix_from_quat(quat_from_axis_angle(d, np.linalg.norm(d)))
    out[:3, 3] = H[:3, 3] + rng.normal(0.0, SIGMA_POS_CAM)
    return out


def _stats(values: list[float], scale: float = 1.0) -> dict[str, float]:
    a = np.asarray(values) * scale
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "n": int(a.size)}


def episode(robot: Robot, config: FilterConfig, rate: float, seed: int,
            latency: tuple[float, float] = (0.05, 0.15)) -> dict[str, list]:
    """One approach; returns raw timing [s] and error samples [m, rad]."""
    rng = np.random.default_rng(seed)
    H_0o = grasp_object.random_object_pose(seed)
    q0 = np.asarray(SCENARIO.q0_a)
    dq = np.deg2rad(rng.uniform(-20.0, 20.0, 7))

    def joint(t: float) -> tuple[np.ndarray, np.ndarray]:
        s = t / DURATION
        ds = (30 * s**2 - 60 * s**3 + 30 * s**4) / DURATION if 0 <= s <= 1 else 0.0
        return q0 + dq * _quintic(s), dq * ds

    filt = ObjectPoseFilter(config, robot)
    out: dict[str, list] = {k: [] for k in ("predict", "update", "est", "raw", "est_rot",
                                            "raw_rot")}
    every = int(round(1.0 / (rate * DT)))
    queue: list[tuple[float, float, np.ndarray]] = []  # (arrival, stamp, H_c^o)
    for k in range(int(DURATION / DT) + 1):
        t = k * DT
        q, qd = joint(t)
        t0 = time.perf_counter()
        filt.on_joint_state(t, q, qd)
        out["predict"].append(time.perf_counter() - t0)
        H_true = np.linalg.inv(robot.fk(q, "camera")) @ H_0o
        if k % every == 0:
            H_meas = _noisy(H_true, rng)
            queue.append((t + rng.uniform(*latency), t, H_meas))
            out["raw"].append(float(np.linalg.norm(H_meas[:3, 3] - H_true[:3, 3])))
            out["raw_rot"].append(rotation_angle_between(H_meas[:3, :3], H_true[:3, :3]))
        while queue and queue[0][0] <= t:
            _, stamp, H_meas = queue.pop(0)
            t0 = time.perf_counter()
            filt.on_measurement(stamp, H_meas)
            out["update"].append(time.perf_counter() - t0)
        if k % 10 == 0 and filt.initialised:
            est = filt.estimate(t)
            out["est"].append(float(np.linalg.norm(est.transform_object_to_base[:3, 3]
                                                   - H_0o[:3, 3])))
            out["est_rot"].append(rotation_angle_between(est.transform_object_to_base[:3, :3],
                                                         H_0o[:3, :3]))
    out["counters"] = [filt.counters]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=10, help="episodes per configuration and rate")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--replay", choices=("composed", "sequential"), default="composed",
                   help="delayed-measurement replay of the filter (sequential: the 1 ms loop)")
    args = p.parse_args(argv)
    robot = Robot()
    result: dict[str, object] = {
        "episodes": args.n, "seed": args.seed, "duration_s": DURATION, "replay": args.replay,
        "noise": {"sigma_pos_cam_mm": (SIGMA_POS_CAM * 1e3).tolist(),
                  "sigma_rot_deg": float(np.rad2deg(SIGMA_ROT)), "latency_ms": [50, 150]},
        "runs": {},
    }
    cases = [(name, rate, (0.05, 0.15)) for name in CONFIGS for rate in (6.0, 30.0)]
    cases.append(("tuned", 30.0, (0.0, 0.0)))  # on time: the bare update, no replay
    for name, rate, latency in cases:
        acc: dict[str, list] = {}
        config = replace(CONFIGS[name], replay=args.replay)
        for i in range(args.n):
            for key, values in episode(robot, config, rate, args.seed + i,
                                       latency).items():
                acc.setdefault(key, []).extend(values)
        counters = {k: sum(c[k] for c in acc["counters"]) for k in acc["counters"][0]}
        run = {
            "update_ms": _stats(acc["update"], 1e3),
            "predict_ms": _stats(acc["predict"], 1e3),
            "estimate_translation_error_mm": _stats(acc["est"], 1e3),
            "raw_translation_error_mm": _stats(acc["raw"], 1e3),
            "estimate_rotation_error_deg": _stats(acc["est_rot"], 180 / np.pi),
            "raw_rotation_error_deg": _stats(acc["raw_rot"], 180 / np.pi),
            "counters": counters,
        }
        label = f"{name}_{rate:g}hz" + ("_no_latency" if latency[1] == 0 else "")
        result["runs"][label] = run
        print(f"{label:22s} update {run['update_ms']['median']:.3f}/"
              f"{run['update_ms']['p95']:.3f} ms  predict "
              f"{run['predict_ms']['median']:.3f} ms  est "
              f"{run['estimate_translation_error_mm']['median']:.2f}/"
              f"{run['estimate_translation_error_mm']['p95']:.2f} mm  raw "
              f"{run['raw_translation_error_mm']['median']:.2f}/"
              f"{run['raw_translation_error_mm']['p95']:.2f} mm  gated "
              f"{counters['measurements_gated']}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
