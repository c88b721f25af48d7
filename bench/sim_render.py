"""Camera render time per frame for each backend and resolution.

``python -m bench.sim_render --json PATH [--n N]``: from start pose (6.1a) with the
object at (6.3) pose seed 0 in view, renders N frames (after one warm-up frame) at
1024^2 (``CAMERA``) and 512^2 (``CAMERA.scaled(0.5)``) with every backend that loads
on this machine, and reports the median and p95 wall time per frame [s].
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb

from models.grasp_object import random_object_pose
from models.params import CAMERA, HAND, SCENARIO
from services.sim.camera import BACKENDS, Renderer, RendererUnavailableError
from services.sim.world import World

SCALES = (1.0, 0.5)


def run(n: int) -> dict[str, Any]:
    """Timings {backend: {"1024x1024": {...}, "512x512": {...}} or {"error": ...}}."""
    world = World()
    world.reset(np.asarray(SCENARIO.q0_a), np.asarray(HAND.q_h0), random_object_pose(0))
    H_cb = world.transform_camera_to_base()
    results: dict[str, Any] = {}
    try:
        for backend in BACKENDS:
            try:
                renderer = Renderer(world.client, backend)  # type: ignore[arg-type]
            except RendererUnavailableError as exc:
                results[backend] = {"error": str(exc)}
                continue
            with renderer:
                per_size = {}
                for scale in SCALES:
                    K = CAMERA.scaled(scale) if scale != 1.0 else CAMERA
                    renderer.render_bgr(H_cb, K)  # warm-up
                    times = []
                    for _ in range(n):
                        t0 = time.perf_counter()
                        renderer.render_bgr(H_cb, K)
                        times.append(time.perf_counter() - t0)
                    per_size[f"{K.width}x{K.height}"] = {
                        "n": n, "median_s": float(np.median(times)),
                        "p95_s": float(np.percentile(times, 95)),
                        "min_s": float(np.min(times))}
                results[backend] = per_size
    finally:
        world.close()
    return results


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m bench.sim_render",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, required=True, help="output JSON file")
    parser.add_argument("--n", type=int, default=20, help="frames per configuration")
    args = parser.parse_args(argv)
    results = run(args.n)
    doc = {"benchmark": "sim_render", "pybullet_api": pb.getAPIVersion(),
           "machine": platform.machine(), "results": results}
    for backend, sizes in results.items():
        if "error" in sizes:
            print(f"{backend:5s} unavailable: {sizes['error']}")
            continue
        for size, r in sizes.items():
            print(f"{backend:5s} {size:9s} median {r['median_s'] * 1e3:7.1f} ms  "
                  f"p95 {r['p95_s'] * 1e3:7.1f} ms  (n={r['n']})")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
