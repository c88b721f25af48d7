"""The observation logic alone (issue 14): from the start state to a valid estimate.

``python -m bench.observe --n 200 --q0 a|b --seed S --json F``

Per pose (``random_object_pose(S + i)``, (6.3)) in one process, with the real pieces and
no controller: the sim's cell (``SimCore``, the realism profile by default: the episode
draw of seed S + i, the camera sensor model of the sim node) renders frames at
``--rate`` Hz of sim time with the arm at rest; vision (``services.vision.node.measure``
with the profile's calibration) measures each; the estimator's filter takes the joint
states and the accepted measurements (valid after its ``min_confirmations``), rough
measurements give the estimator's rough pose (``services.estimator.rough``). The arm
and the object are at rest, so each view is rendered once and every frame is the
sensor model of that render with its own noise (the renders would be identical). Without a
valid estimate within ``--look-after`` of the start or of the last view, the planner's
view choice (``services.planner.viewpoint``: the rough pose's view, or the search's)
and its (4.46) move (IPOPT, ``OfflinePlanner.plan_move``; the move must keep the point
looked at in the image and the hand clear above it, as the planner node checks) are
computed, and the arm is put at
the view's joints (the move is not simulated: the move's duration T counts as sim
time). At most ``--max-views`` views.

Time to a valid estimate [s sim], as launch.py would spend it: the look windows that
ended without one, per view ``--plan-lead`` (the request's start lead) + T + ``--settle``,
then the frames until the valid one. Reported: share of poses with a valid estimate,
moves per pose, time to a valid estimate (median, p95), and the estimate's error
against the truth; each failure with its reason.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from bench.e2e import source_revision
from common.convert import matrix_from_pose
from models import grasp_object as obj
from models.params import CAMERA, HAND, SCENARIO
from models.realism import Realism
from schemas.image import CameraImage
from services.estimator.ekf import ObjectPoseFilter
from services.estimator.rough import rough_pose
from services.planner.config import PlannerConfig
from services.planner.node import VIEW_CANDIDATES
from services.planner.planner import OfflinePlanner
from services.planner.viewpoint import ViewError, ViewPlanner
from services.sim.camera_sensor import CameraSensor, frame_rng
from services.sim.core import SimConfig, SimCore
from services.vision.detector.pose import MarkerPoseEstimator
from services.vision.node import measure

START = {"a": SCENARIO.q0_a, "b": SCENARIO.q0_b}


def _stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0, "median": None, "p95": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"n": len(a), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


class Observation:
    """The pieces of one observation study (module docstring), built once."""

    def __init__(self, args: argparse.Namespace, planner: OfflinePlanner | None = None) -> None:
        self.args = args
        self.realism = Realism.ideal() if args.ideal else Realism.default()
        self.sim = SimCore(SimConfig(realism=self.realism, renderer=args.renderer,
                                     camera_scale=args.camera_scale))
        cam = self.realism.camera
        self.sensor = CameraSensor(cam) if cam.sensor_on else None
        calibration = cam.calibration_result(0)
        self.calibration = None if calibration.exact else calibration
        self.intrinsics = self.sim.config.intrinsics()
        self.vision = MarkerPoseEstimator(intrinsics=self.intrinsics)
        self.views = ViewPlanner(CAMERA)
        t0 = time.perf_counter()
        self.planner = planner or OfflinePlanner(PlannerConfig())
        self.planner_build_s = time.perf_counter() - t0

    def _frame(self, render: np.ndarray, t: float, k: int) -> CameraImage:
        """The camera's image at sim time t of frame k: the sensor model of the sim node
        on the render (the arm at rest: the render is that of the view, taken once)."""
        pixels = render
        if self.sensor is not None:
            draw = self.sim.episode_draw
            pixels = self.sensor.apply(pixels, self.intrinsics,
                                       lighting_gain=draw.camera.lighting_gain,
                                       rng=frame_rng(draw.seed, k))
        i = self.intrinsics
        return CameraImage.from_array(pixels, encoding="bgr8", exposure_stamp=t,
                                      fx=i.fx, fy=i.fy, cx=i.cx, cy=i.cy)

    def _look(self, flt: ObjectPoseFilter, q: np.ndarray, t0: float, k0: int
              ) -> tuple[float | None, np.ndarray | None, int, dict]:
        """Frames from sim time t0 for --look-after: (time of the valid estimate or None,
        the newest rough H_0^o, frames taken, vision statuses)."""
        a = self.args
        period = 1.0 / a.rate
        n_frames = int(math.floor(a.look_after * a.rate + 1e-9)) + 1
        rough, statuses = None, {"ok": 0, "rough": 0, "no_detection": 0}
        zero = np.zeros(7)
        render = self.sim.render()  # the arm and the object at rest: the same every frame
        for j in range(n_frames):
            t = t0 + j * period
            flt.on_joint_state(t, q, zero)
            msg, _ = measure(self.vision, self._frame(render, t, k0 + j),
                             calibration=self.calibration)
            statuses[msg.status] += 1
            flt.on_joint_state(t + 1e-3, q, zero)
            if msg.status == "ok":
                flt.on_measurement(t, matrix_from_pose(msg.pose_obj_in_cam))
                est = flt.estimate()
                if est is not None and est.valid:
                    return t, None, j + 1, statuses
            elif msg.status == "rough" and not flt.initialised:
                H0c = flt.camera_pose_at(t)
                candidates = [matrix_from_pose(p)
                              for p in (msg.pose_obj_in_cam, *msg.alternatives)]
                rough = rough_pose(candidates, H0c) if H0c is not None else rough
        return None, rough, n_frames, statuses

    def _view(self, q_now: np.ndarray, rough: np.ndarray | None,
              taken: list[np.ndarray]) -> tuple[np.ndarray, float, dict]:
        """The planner's view and its move: (q_goal, move duration T [s], record)."""
        if rough is None:
            views = [self.views.search_view(q_now, taken)]
        else:
            views = self.views.views_for_pose(q_now, rough, rough=True, limit=VIEW_CANDIDATES)
        reason = "no view"
        for view in views:
            res, spline, T = self.planner.plan_move(q_now, view.q)
            if spline is None:
                reason = f"move not solved: {res.status}"
                continue
            problem = self.views.move_problem(spline, view, rough is not None)
            if problem is not None:
                reason = problem
                continue
            return view.q, T, {"source": view.source, "move_s": T,
                               "markers_expected": list(view.markers_seen), **view.params}
        raise ViewError(reason)

    def episode(self, q0_name: str, seed: int) -> dict:
        """One pose: looks and views until a valid estimate (module docstring)."""
        a = self.args
        H_ob = obj.random_object_pose(seed)
        q = np.asarray(START[q0_name], dtype=float)
        self.sim.reset(q, H_ob, seed=seed)
        flt = ObjectPoseFilter()
        t, k, taken, moves = 0.0, 0, [q.copy()], []
        out: dict = {"seed": seed, "valid": False, "moves": moves}
        while True:
            t_valid, rough, n, statuses = self._look(flt, q, t, k)
            k += n
            if t_valid is not None:
                est = flt.estimate()
                H = est.transform_object_to_base
                out.update(valid=True, time_to_valid_s=t_valid, frames=k,
                           error_mm=1e3 * float(np.linalg.norm(H[:3, 3] - H_ob[:3, 3])),
                           error_deg=float(np.degrees(np.arccos(np.clip(
                               (np.trace(H[:3, :3].T @ H_ob[:3, :3]) - 1) / 2, -1, 1)))))
                return out
            t += a.look_after
            if len(moves) >= a.max_views:
                out["reason"] = f"object not found after {len(moves)} observation views"
                return out
            try:
                q, T, record = self._view(q, rough, taken)
            except ViewError as exc:
                out["reason"] = f"no observation view: {exc}"
                return out
            record["why"] = "a rough pose" if rough is not None else "no markers"
            record["statuses_before"] = statuses
            moves.append(record)
            taken.append(q.copy())
            t += a.plan_lead + T + a.settle
            self.sim.world.reset(q, np.asarray(HAND.q_h0), H_ob)
            flt.reset()


def report(args: argparse.Namespace, episodes: list[dict], build_s: float,
           wall_s: float, revision: dict | None = None) -> dict:
    """The JSON report of a study; ``revision`` is the source revision taken when the
    study started (the code it imported), by default the tree's now."""
    valid = [e for e in episodes if e["valid"]]
    n_moves = [len(e["moves"]) for e in episodes]
    return {
        "config": {"n": args.n, "q0": args.q0, "seed": args.seed,
                   "profile": "ideal" if args.ideal else "realism",
                   "camera_scale": args.camera_scale, "rate_hz": args.rate,
                   "look_after_s": args.look_after, "max_views": args.max_views,
                   "plan_lead_s": args.plan_lead, "settle_s": args.settle,
                   "renderer": args.renderer, **(revision or source_revision())},
        "n": len(episodes), "valid": len(valid),
        "valid_rate": len(valid) / len(episodes) if episodes else None,
        "moves_histogram": np.bincount(n_moves, minlength=args.max_views + 1).tolist(),
        "time_to_valid_s": _stats([e["time_to_valid_s"] for e in valid]),
        "time_to_valid_after_moves_s": _stats([e["time_to_valid_s"] for e in valid
                                               if e["moves"]]),
        "estimate_error_mm": _stats([e["error_mm"] for e in valid]),
        "estimate_error_deg": _stats([e["error_deg"] for e in valid]),
        "move_s": _stats([m["move_s"] for e in episodes for m in e["moves"]]),
        "failures": [{"seed": e["seed"], "reason": e.get("reason")} for e in episodes
                     if not e["valid"]],
        "planner_build_s": build_s, "wall_s": wall_s,
        "episodes": episodes,
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line of the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=200)
    p.add_argument("--q0", choices=sorted(START), default="a")
    p.add_argument("--seed", type=int, default=0, help="first (6.3) pose seed")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--ideal", action="store_true", help="every realism effect off")
    p.add_argument("--camera-scale", type=float, default=1.0)
    p.add_argument("--rate", type=float, default=10.0, help="[Hz sim] camera rate")
    p.add_argument("--look-after", type=float, default=2.0, help="[s sim]")
    p.add_argument("--max-views", type=int, default=3)
    p.add_argument("--plan-lead", type=float, default=3.0, help="[s sim]")
    p.add_argument("--settle", type=float, default=0.5, help="[s sim]")
    p.add_argument("--renderer", choices=("egl", "tiny"), default="egl")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    revision = source_revision()  # before the study: later edits of the tree are not in it
    study = Observation(args)
    t0 = time.perf_counter()
    episodes = []
    for i in range(args.n):
        e = study.episode(args.q0, args.seed + i)
        episodes.append(e)
        print(f"seed {e['seed']}: {'valid' if e['valid'] else 'NOT FOUND'}"
              f" after {len(e['moves'])} moves"
              + (f", {e['time_to_valid_s']:.2f} s, {e['error_mm']:.2f} mm" if e["valid"]
                 else f" ({e.get('reason')})"), flush=True)
    out = report(args, episodes, study.planner_build_s, time.perf_counter() - t0, revision)
    first = (f"bench.observe (6.1{args.q0}): valid estimate for {out['valid']} of {out['n']}"
             f" poses ({100 * out['valid_rate']:.1f} %)")
    if out["failures"]:
        first += f"; {len(out['failures'])} NOT FOUND"
    print(first)
    if out["valid"]:
        tv, err = out["time_to_valid_s"], out["estimate_error_mm"]
        print(f"  moves per pose {out['moves_histogram']}; time to a valid estimate median "
              f"{tv['median']:.2f} s, p95 {tv['p95']:.2f} s (sim); estimate error median "
              f"{err['median']:.2f} mm")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0 if not out["failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
