"""Bench of the online update (Sec. 4.5): latency of IK + QP (4.68) + re-interpolation.

    python -m bench.online_update --n 500 --seed 0 --json bench/results/online_update.json

Offline plans are made for a few object poses (6.3) (seeds S, S+1, ...); each of the N
updates perturbs one plan's pose by up to 3 cm / 5 deg (uniform direction, uniform
magnitude), picks t_act uniformly in [0, 0.85 T1] of the approach, and runs the
approach update (4.68), (4.69) from the offline plan (a fresh reset per update, the
QPs set up once and warm-started); every 5th update also runs segments 2, 3 once.
Reported: wall times in ms (median, p95, max), the same update's CPU time of the
computing thread (``update_cpu_ms``: less sensitive to other load on the machine), the
load average, IK convergence rate, QP success rate and which path solved the QP
(``qp_methods``: "kkt" = the condensed equality optimum met every inequality, "osqp" =
an inequality was active), verification pass rate. Every IK failure is re-tried
offline from 64 random seeds (``ik_failures``): a target that none of them reaches is
counted as unreachable, and ``ik_converged_rate_reachable`` is the rate over the
others (``ik_converged_rate`` stays the rate over all updates).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from models.grasp_object import random_object_pose
from models.params import LIMITS
from services.planner.errors import IKError
from services.planner.ik import solve_hand_ik
from services.planner.messages import outcome_to_plan
from services.planner.online import OnlineUpdater
from services.planner.planner import OfflinePlanner


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "n": int(a.size)}


def run(n: int, seed: int, n_plans: int = 3) -> dict[str, object]:
    """The bench; returns the JSON-able result."""
    warnings.filterwarnings("ignore", category=PendingDeprecationWarning)
    planner = OfflinePlanner()
    plans = []
    s = seed
    while len(plans) < n_plans and s < seed + 20:
        H = random_object_pose(s)
        out = planner.plan(H)
        if out.success:
            plans.append((H, outcome_to_plan(out, "bench", 1, 0.0)))
        s += 1
    up = OnlineUpdater(robot=planner.robot)
    rng = np.random.default_rng(seed)
    load_before = os.getloadavg()
    qp, upd, ver, ik, gr, cpu = [], [], [], [], [], []
    methods: dict[str, int] = {}
    ik_failures: list[dict[str, object]] = []
    ik_ok = ik_n = qp_ok = qp_n = ver_ok = gr_ok = gr_n = 0
    failures: dict[str, int] = {}
    for i in range(n):
        H, plan = plans[i % len(plans)]
        up.reset(plan, H)
        d, r = rng.normal(size=3), rng.normal(size=3)
        Hn = H.copy()
        Hn[:3, :3] = Rotation.from_rotvec(
            r / np.linalg.norm(r) * np.deg2rad(rng.uniform(0, 5.0))).as_matrix() @ H[:3, :3]
        Hn[:3, 3] = H[:3, 3] + d / np.linalg.norm(d) * rng.uniform(0, 0.03)
        T1 = up.segments["approach"].duration
        t_act = rng.uniform(0.0, 0.85 * T1)
        out = up.update_approach(Hn, t_act)
        ik_n += 1
        if out.failure == "ik":
            ik_failures.append(_diagnose_ik(up, H, Hn, t_act, out.reason))
        if out.qp_method:
            methods[out.qp_method] = methods.get(out.qp_method, 0) + 1
        if out.failure != "ik":
            ik_ok += 1
            ik.append(out.timings_ms["ik"])
            qp_n += 1
        if "qp" in out.timings_ms:
            qp.append(out.timings_ms["qp"])
        if out.failure not in ("ik", "qp", "horizon"):
            qp_ok += 1
            upd.append(out.timings_ms["update"])
            cpu.append(out.timings_ms["update_cpu"])
            ver.append(out.timings_ms.get("verify", float("nan")))
        if out.ok:
            ver_ok += 1
        else:
            failures[out.failure] = failures.get(out.failure, 0) + 1
        if out.ok and i % 5 == 0:
            up.commit(out)
            t0 = time.perf_counter()
            o2 = up.update_grasp_retreat(0.9 * T1 - up.config.dt_prime)
            gr_n += 1
            if o2.ok:
                gr_ok += 1
                gr.append((time.perf_counter() - t0) * 1e3 - o2.timings_ms.get("verify", 0.0))
            else:
                failures["grasp_retreat_" + o2.failure] = (
                    failures.get("grasp_retreat_" + o2.failure, 0) + 1)
    unreachable = sum(1 for f in ik_failures if not f["reachable"])
    return {
        "n": n, "seed": seed, "plans": len(plans),
        "load_average_1_5_15": {"before": list(load_before), "after": list(os.getloadavg())},
        "qp_ms": _stats(qp), "update_ms": _stats(upd), "update_cpu_ms": _stats(cpu),
        "ik_ms": _stats(ik), "qp_methods": methods,
        "verify_ms": _stats(ver), "grasp_retreat_update_ms": _stats(gr),
        "ik_converged_rate": ik_ok / max(ik_n, 1),
        "ik_converged_rate_reachable": ik_ok / max(ik_n - unreachable, 1),
        "ik_unreachable": unreachable, "ik_failures": ik_failures,
        "qp_solved_rate": qp_ok / max(qp_n, 1),
        "verified_rate": ver_ok / max(n, 1),
        "grasp_retreat_ok_rate": gr_ok / max(gr_n, 1),
        "failures": failures,
        "perturbation": {"max_translation_m": 0.03, "max_rotation_deg": 5.0},
    }


def _diagnose_ik(up: OnlineUpdater, H: np.ndarray, Hn: np.ndarray, t_act: float,
                 reason: str, n_seeds: int = 64) -> dict[str, object]:
    """Why the update's IK failed: is the moved hand pose reachable from any seed?"""
    a = up.segments["approach"]
    q_end = a.sample(np.array([a.t_end]))[0][:, 0]
    target = Hn @ np.linalg.inv(H) @ up.robot.fk(q_end, "hand")
    q_max = np.asarray(LIMITS.q_max)
    rng = np.random.default_rng(0)
    reachable = False
    for _ in range(n_seeds):
        seed = rng.uniform(-0.98 * q_max, 0.98 * q_max)
        try:
            solve_hand_ik(up.robot, target, seed, seed, max_iter=300, extra_seeds=0)
        except IKError:
            continue
        reachable = True
        break
    return {"t_act": float(t_act), "reason": reason, "reachable": reachable,
            "seed_limit_ratio": float(np.max(np.abs(q_end) / q_max))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    res = run(args.n, args.seed)
    text = json.dumps(res, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
