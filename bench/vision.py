"""Vision accuracy and latency on sim-rendered approach frames (Sec. 3.1, (3.6)).

``python -m bench.vision --n N --seed S --json PATH [--per-approach K] [--repeats R]``

Frames: approach motions (``bench.approach``) from the start states (6.1a) and (6.1b)
alternately, K frames each, towards a camera pose 0.25 m above the grasp point of an
object placed by ``random_object_pose`` (6.3); fingers at q_h,0. Each frame is rendered
at 1024^2 by ``services.sim.world.World.render`` (``--renderer``) and encoded to the wire
format; the timed part is what the node does for one received image: decode the wire
bytes, gray conversion, detection, PnP and building the measurement (in one process;
the render is not timed). Each frame is processed R times for the latency figures.

Errors against the truth H_c^o = inv(H_0^c) H_0^o of the sim: translation |t - t*|
[mm] and rotation angle of R^T R* [deg], over all detections and over those with the
camera within 0.4 m of the object origin (|t*| <= 0.4 m). A "gross" error is > 10 mm
or > 2 deg. Prints and writes a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import Counter
from pathlib import Path

import numpy as np

from bench.approach import ApproachError, approach_configurations
from models import grasp_object
from models.params import CAMERA, HAND, SCENARIO
from models.robot import Robot
from models.rotations import rotation_angle_between
from schemas.image import CameraImage
from schemas.wire import decode, encode
from services.sim.world import World
from services.vision.detector import MarkerPoseEstimator
from services.vision.node import measure

NEAR = 0.4  # [m] camera-object distance of the "near" bin


def approach_frames(n: int, seed: int, per_approach: int = 10, renderer: str | None = None):
    """Yield (start, s, H_0^o, BGR image, truth H_c^o) for ``n`` approach frames.

    ``renderer`` ("tiny" or "egl") is passed to ``World``; None keeps its default.
    """
    robot = Robot()
    world = World() if renderer is None else World(renderer)
    try:
        k = 0
        produced = 0
        while produced < n:
            start = "a" if k % 2 == 0 else "b"
            q0 = np.asarray(SCENARIO.q0_a if start == "a" else SCENARIO.q0_b)
            H_obj = grasp_object.random_object_pose(seed * 1000 + k)
            k += 1
            try:
                qs = approach_configurations(robot, q0, H_obj, per_approach)
            except ApproachError:
                continue
            for i, q in enumerate(qs):
                if produced >= n:
                    break
                world.reset(q, np.asarray(HAND.q_h0), H_obj)
                image = world.render(CAMERA)
                truth = (np.linalg.inv(world.transform_camera_to_base())
                         @ world.transform_object_to_base())
                produced += 1
                yield start, i / max(per_approach - 1, 1), H_obj, image, truth
    finally:
        world.close()


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"n": 0, "median": None, "p95": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def run(n: int, seed: int, per_approach: int = 10, repeats: int = 3,
        renderer: str | None = None) -> dict:
    """Process ``n`` frames; returns the summary dictionary."""
    estimator = MarkerPoseEstimator()
    latency_ms: list[float] = []
    rows = []
    reasons: Counter[str] = Counter()
    for start, s, _, image, truth in approach_frames(n, seed, per_approach, renderer):
        img = CameraImage.from_array(image, encoding="bgr8", exposure_stamp=0.0,
                                     fx=CAMERA.fx, fy=CAMERA.fy, cx=CAMERA.cx, cy=CAMERA.cy)
        data = encode(img, stamp=0.0, seq=0, source="bench")
        for _ in range(repeats):
            t0 = time.perf_counter()
            _, received = decode(data, CameraImage)
            msg, result = measure(estimator, received)
            latency_ms.append((time.perf_counter() - t0) * 1e3)
        distance = float(np.linalg.norm(truth[:3, 3]))
        row = {"start": start, "s": round(s, 3), "distance_m": distance,
               "status": msg.status, "reason": result.reason,
               "marker_ids": result.marker_ids, "rejected_ids": result.rejected_ids}
        if result.ok:
            H = result.transform_object_to_camera
            row["t_err_mm"] = float(np.linalg.norm(H[:3, 3] - truth[:3, 3]) * 1e3)
            row["r_err_deg"] = float(np.rad2deg(rotation_angle_between(H[:3, :3],
                                                                      truth[:3, :3])))
            row["rms_px"] = result.reprojection_rms_px
        else:
            reasons[result.reason] += 1
        rows.append(row)

    def errors(select) -> dict:
        sel = [r for r in rows if select(r)]
        ok = [r for r in sel if r["status"] == "ok"]
        return {
            "frames": len(sel),
            "detection_rate": len(ok) / len(sel) if sel else None,
            "translation_mm": _stats([r["t_err_mm"] for r in ok]),
            "rotation_deg": _stats([r["r_err_deg"] for r in ok]),
            "gross_errors": sum(r["t_err_mm"] > 10 or r["r_err_deg"] > 2 for r in ok),
        }

    lat = _stats(latency_ms)
    return {
        "n_frames": len(rows),
        "seed": seed,
        "per_approach": per_approach,
        "repeats": repeats,
        "renderer": renderer or "World default",
        "image_px": [CAMERA.width, CAMERA.height],
        "latency_ms": {"median": lat["median"], "p95": lat["p95"], "max": lat["max"],
                       "samples": lat["n"]},
        "latency_budget_p95_ms": 15.0,
        "detection_rate": errors(lambda r: True)["detection_rate"],
        "no_detection_reasons": dict(reasons),
        "all": errors(lambda r: True),
        f"within_{NEAR}m": errors(lambda r: r["distance_m"] <= NEAR),
        f"beyond_{NEAR}m": errors(lambda r: r["distance_m"] > NEAR),
        "frames": rows,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=60, help="number of frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--per-approach", type=int, default=10, help="frames per approach")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per frame")
    p.add_argument("--renderer", choices=("tiny", "egl"), default=None,
                   help="sim renderer (default: World's default)")
    p.add_argument("--json", type=Path, default=None, help="write the summary here")
    args = p.parse_args(argv)
    summary = run(args.n, args.seed, args.per_approach, args.repeats,
                  args.renderer)
    short = {k: v for k, v in summary.items() if k != "frames"}
    print(json.dumps(short, indent=2))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2, default=float) + "\n")
    ok = summary["latency_ms"]["p95"] is not None and not math.isnan(summary["latency_ms"]["p95"])
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
