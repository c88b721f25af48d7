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
an inequality was active), verification pass rate.

Reach: before each update the moved grasp pose at the old grasp angle is classified
by the exact closed-form IK (``models.ik.solve``, full joint limits): ``ik_unreachable``
counts the targets out of reach. The update's own IK is the closed form within the
QP's joint bounds; when it has no solution the grasp angle is re-selected
(``updates_regrasped``, by reachable / unreachable target). As in the online loop, a
re-selected approach counts only together with the update of segments 2, 3 computed at
once (``grasp_retreat_after_regrasp``; failing, the whole update fails as
``regrasp_swing``). Reported separately: ``unreachable_absorbed`` (out-of-reach targets
whose update still succeeded by re-selection), ``failed_on_reachable`` (updates of
reachable targets that failed, by reason) and ``failed_on_unreachable``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from models import ik as closed_form
from models.grasp_object import random_object_pose
from services.planner.config import PlannerConfig
from services.planner.messages import outcome_to_plan
from services.planner.online import OnlineUpdater
from services.planner.planner import OfflinePlanner


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "n": int(a.size)}


def run(n: int, seed: int, n_plans: int = 3, reach_stretch_m: float | None = None
        ) -> dict[str, object]:
    """The bench; returns the JSON-able result. ``reach_stretch_m``: the plans' grasp
    selection keeps the wrist this far from full stretch (None: the planner default;
    0: grasps as near the reach as the joint margin allows, as before issue 12)."""
    warnings.filterwarnings("ignore", category=PendingDeprecationWarning)
    cfg = PlannerConfig()
    if reach_stretch_m is not None:
        cfg = replace(cfg, reach_stretch_m=reach_stretch_m)
    planner = OfflinePlanner(cfg)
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
    unreachable = absorbed = ik_ok_reachable = 0
    regrasped = {"reachable": 0, "unreachable": 0}
    failed_reach: dict[str, int] = {}
    failed_unreach: dict[str, int] = {}
    regrasp_change_deg: list[float] = []
    after_regrasp = {"n": 0, "ok": 0}  # segments 2, 3 updated after a re-selection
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
        reachable = _reachable(up, H, Hn)
        phi_old = up.phi_approach
        out = up.update_approach(Hn, t_act)
        ik_n += 1
        unreachable += int(not reachable)
        key = "reachable" if reachable else "unreachable"
        if out.regrasped:
            regrasped[key] += 1
            regrasp_change_deg.append(float(np.degrees(abs(out.phi_g - phi_old))))
        # a re-selected approach is published only with its swing update, computed at
        # once (services.planner.online_node: otherwise the reference steps at T1)
        failure = out.failure
        if out.ok and out.regrasped:
            up.commit(out)
            swing = up.update_grasp_retreat(t_act)
            after_regrasp["n"] += 1
            after_regrasp["ok"] += int(swing.ok)
            failure = "" if swing.ok else "regrasp_swing"
        if failure:
            book = failed_reach if reachable else failed_unreach
            book[failure] = book.get(failure, 0) + 1
        elif not reachable:
            absorbed += 1
        if out.failure == "ik":
            ik_failures.append({"t_act": float(t_act), "reason": out.reason,
                                "reachable": reachable})
        if out.qp_method:
            methods[out.qp_method] = methods.get(out.qp_method, 0) + 1
        if out.failure != "ik":
            ik_ok += 1
            ik_ok_reachable += int(reachable)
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
        if out.ok and i % 5 == 0 and not out.regrasped:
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
    return {
        "n": n, "seed": seed, "plans": len(plans), "reach_stretch_m": cfg.reach_stretch_m,
        "plan_phi_g_deg": [float(np.degrees(p.grasp.phi_g)) for _, p in plans if p.grasp],
        "load_average_1_5_15": {"before": list(load_before), "after": list(os.getloadavg())},
        "qp_ms": _stats(qp), "update_ms": _stats(upd), "update_cpu_ms": _stats(cpu),
        "ik_ms": _stats(ik), "qp_methods": methods,
        "verify_ms": _stats(ver), "grasp_retreat_update_ms": _stats(gr),
        "ik_converged_rate": ik_ok / max(ik_n, 1),
        "ik_converged_rate_reachable": ik_ok_reachable / max(ik_n - unreachable, 1),
        "ik_unreachable": unreachable, "ik_failures": ik_failures,
        "updates_regrasped": sum(regrasped.values()), "updates_regrasped_by_target": regrasped,
        "unreachable_absorbed": absorbed,
        "unreachable_absorbed_rate": absorbed / unreachable if unreachable else None,
        "failed_on_reachable": failed_reach, "failed_on_unreachable": failed_unreach,
        "regrasp_change_deg": _stats(regrasp_change_deg),
        "grasp_retreat_after_regrasp": after_regrasp,
        "qp_solved_rate": qp_ok / max(qp_n, 1),
        "verified_rate": ver_ok / max(n, 1),
        "grasp_retreat_ok_rate": gr_ok / max(gr_n, 1),
        "failures": failures,
        "perturbation": {"max_translation_m": 0.03, "max_rotation_deg": 5.0},
    }


def _reachable(up: OnlineUpdater, H: np.ndarray, Hn: np.ndarray) -> bool:
    """Is the moved grasp pose at the old grasp angle reachable (closed form, exact)?"""
    a = up.segments["approach"]
    q_end = a.sample(np.array([a.t_end]))[0][:, 0]
    target = Hn @ np.linalg.inv(H) @ up.robot.fk(q_end, "hand")
    try:
        closed_form.solve(target, "hand", q_end)
    except closed_form.Unreachable:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--reach-stretch", type=float, default=None,
                    help="[m] the plans' stretch margin (default: the planner's; 0: grasps "
                         "near the reach, where moved targets leave it)")
    args = ap.parse_args(argv)
    res = run(args.n, args.seed, reach_stretch_m=args.reach_stretch)
    text = json.dumps(res, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
