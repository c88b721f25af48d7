"""Perception chain on sim renders: vision (Sec. 3.1, (3.6)) into the EKF (Sec. 3.2, (3.22)).

``python -m bench.perception --n N --seed S --json PATH [--rate HZ] [--duration T]``

Motions: approaches (``bench.approach``) from the start states (6.1a) and (6.1b)
alternately, towards a camera pose 0.25 m above the grasp point of an object placed by
``random_object_pose`` (6.3); the joint path is the straight line q0 -> q_goal with a
quintic time law over ``duration`` seconds (rest to rest), fingers at q_h,0.

Vision: frames at ``rate`` Hz along each motion (``n`` frames in all), rendered at
1024^2 by ``services.sim.world.World`` (default renderer unless ``--renderer``) and
encoded to the wire format (``schemas.wire.encode`` of a ``schemas.image.CameraImage``,
not timed). The timed part is what the vision node does for one received image, in one
process: ``decode`` of the wire bytes, gray conversion, detection, PnP and building the
``CameraPoseMeasurement`` (``services.vision.node.measure``). Errors against the sim's
truth H_c^o = inv(H_0^c) H_0^o: translation |t - t*| [mm], rotation angle of R^T R* [deg].

Estimator: ``ObjectPoseFilter`` gets the joint states (q, qd exact) at 1 kHz along the
same motion and each accepted measurement stamped at its exposure, arriving
``vision latency of that frame + transport`` later (the first joint state at or after
the arrival delivers it). Transport defaults to 1.1 ms: image publish -> decoded 0.91 ms
median plus half the typed round trip of a small message, 0.16 ms
(bench/results/transport.json). Update time: ``on_measurement`` including the replay
of the delayed inputs. Estimator errors |d_0^o - d_0^o*| [mm] and rotation [deg] are
evaluated (a) right after each measurement is applied, at its arrival time, and (b) at
100 Hz along the motion from the first measurement on; ``raw`` is the error of the
measurements fed in. The near bin is a camera-object distance |t*| <= 0.4 m (of the
frame for vision and raw errors, of the camera at the evaluation time for the filter).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.approach import ApproachError, approach_configurations
from models import grasp_object
from models.params import CAMERA, HAND, SCENARIO
from models.robot import Robot
from models.rotations import rotation_angle_between
from schemas.image import CameraImage
from schemas.wire import decode, encode
from services.estimator.ekf import FilterConfig, ObjectPoseFilter
from services.sim.node import NodeConfig as SimNodeConfig
from services.sim.world import World
from services.vision.detector import MarkerPoseEstimator
from services.vision.node import measure

NEAR = 0.4  # [m] camera-object distance of the "near" bin
DT = 1e-3  # [s] joint-state period
TRANSPORT_MS = 1.1  # [ms] see the module docstring
#: filter tunings: Table A.5, and R from the measured vision accuracy (~1 mm, 0.3 deg)
TUNINGS = {
    "thesis": FilterConfig(),
    "tuned": FilterConfig(r_diag=(np.deg2rad(0.3) ** 2,) * 3 + (1e-6,) * 3,
                          q_diag=(1e-6,) * 6),
}


def _quintic(s: float) -> tuple[float, float]:
    """Rest-to-rest time law s(tau) and ds/dtau on [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


@dataclass
class Motion:
    """q(t) = q0 + (q1 - q0) s(t / T), static object H_0^o."""

    start: str
    q0: np.ndarray
    q1: np.ndarray
    duration: float
    transform_object_to_base: np.ndarray

    def joint(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        s, ds = _quintic(t / self.duration)
        return self.q0 + s * (self.q1 - self.q0), (ds / self.duration) * (self.q1 - self.q0)


@dataclass
class Frame:
    """One processed image."""

    t: float  # [s] exposure
    distance: float  # [m] |t_c^o*|
    latency_ms: float
    ok: bool
    reason: str
    t_err_mm: float | None = None
    r_err_deg: float | None = None
    H_co: np.ndarray | None = None  # measured H_c^o


@dataclass
class Samples:
    """Collected figures of one run."""

    frames: list[Frame] = field(default_factory=list)
    update_ms: list[float] = field(default_factory=list)
    outcomes: dict[str, int] = field(default_factory=dict)
    delay_ms: list[float] = field(default_factory=list)
    # (distance [m], translation error [m], rotation error [rad]) per evaluation
    at_arrival: list[tuple[float, float, float]] = field(default_factory=list)
    at_100hz: list[tuple[float, float, float]] = field(default_factory=list)


def motions(seed: int, duration: float, robot: Robot):
    """Yield approach motions, (6.1a) and (6.1b) alternately, objects by (6.3)."""
    k = 0
    while True:
        start = "a" if k % 2 == 0 else "b"
        q0 = np.asarray(SCENARIO.q0_a if start == "a" else SCENARIO.q0_b, dtype=float)
        H_obj = grasp_object.random_object_pose(seed * 1000 + k)
        k += 1
        try:
            q1 = approach_configurations(robot, q0, H_obj, 2)[-1]
        except ApproachError:
            continue
        yield Motion(start, q0, q1, duration, H_obj)


def run_vision(world: World, estimator: MarkerPoseEstimator, motion: Motion, rate: float,
               n_max: int) -> list[Frame]:
    """Render and process the frames of one motion (at most ``n_max``)."""
    frames = []
    n = min(int(np.floor(motion.duration * rate + 1e-9)) + 1, n_max)
    for j in range(n):
        t = j / rate
        world.reset(motion.joint(t)[0], np.asarray(HAND.q_h0), motion.transform_object_to_base)
        image = world.render(CAMERA)
        truth = (np.linalg.inv(world.transform_camera_to_base())
                 @ world.transform_object_to_base())
        img = CameraImage.from_array(image, encoding="bgr8", exposure_stamp=t,
                                     fx=CAMERA.fx, fy=CAMERA.fy, cx=CAMERA.cx, cy=CAMERA.cy)
        data = encode(img, stamp=t, seq=j, source="bench")
        t0 = time.perf_counter()
        _, received = decode(data, CameraImage)
        msg, result = measure(estimator, received)
        latency = (time.perf_counter() - t0) * 1e3
        frame = Frame(t, float(np.linalg.norm(truth[:3, 3])), latency, msg.status == "ok",
                      result.reason)
        if frame.ok:
            H = result.transform_object_to_camera
            frame.H_co = H
            frame.t_err_mm = float(np.linalg.norm(H[:3, 3] - truth[:3, 3]) * 1e3)
            frame.r_err_deg = float(np.rad2deg(rotation_angle_between(H[:3, :3],
                                                                      truth[:3, :3])))
        frames.append(frame)
    return frames


def run_filter(robot: Robot, config: FilterConfig, motion: Motion, frames: list[Frame],
               transport_ms: float, out: Samples) -> None:
    """1 kHz joint states along the motion, the measurements at their arrival times."""
    filt = ObjectPoseFilter(config, robot)
    H_0o = motion.transform_object_to_base
    queue = sorted((f.t + (f.latency_ms + transport_ms) * 1e-3, f) for f in frames if f.ok)
    out.delay_ms += [(a - f.t) * 1e3 for a, f in queue]

    def evaluate(t: float, q: np.ndarray) -> tuple[float, float, float]:
        est = filt.estimate(t)
        H = est.transform_object_to_base
        distance = float(np.linalg.norm((np.linalg.inv(robot.fk(q, "camera")) @ H_0o)[:3, 3]))
        return (distance, float(np.linalg.norm(H[:3, 3] - H_0o[:3, 3])),
                rotation_angle_between(H[:3, :3], H_0o[:3, :3]))

    steps = int(round(motion.duration / DT))
    # run on until the last measurement has arrived
    if queue:
        steps = max(steps, int(np.ceil(queue[-1][0] / DT)))
    qi = 0
    for k in range(steps + 1):
        t = round(k * DT, 9)
        q, qd = motion.joint(t)
        filt.on_joint_state(t, q, qd)
        while qi < len(queue) and queue[qi][0] <= t:
            frame = queue[qi][1]
            qi += 1
            t0 = time.perf_counter()
            outcome = filt.on_measurement(frame.t, frame.H_co)
            out.update_ms.append((time.perf_counter() - t0) * 1e3)
            out.outcomes[outcome.value] = out.outcomes.get(outcome.value, 0) + 1
            if filt.initialised:
                out.at_arrival.append(evaluate(t, q))
        if k % 10 == 0 and filt.initialised:
            out.at_100hz.append(evaluate(t, q))


def _stats(values, scale: float = 1.0) -> dict[str, float | int | None]:
    a = np.asarray([v for v in values if v is not None], dtype=float) * scale
    if a.size == 0:
        return {"n": 0, "median": None, "p95": None, "max": None}
    return {"n": int(a.size), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


def _vision_errors(frames: list[Frame]) -> dict:
    ok = [f for f in frames if f.ok]
    return {"frames": len(frames),
            "detection_rate": len(ok) / len(frames) if frames else None,
            "translation_error_mm": _stats(f.t_err_mm for f in ok),
            "rotation_error_deg": _stats(f.r_err_deg for f in ok)}


def _filter_errors(samples: list[tuple[float, float, float]]) -> dict:
    return {"translation_error_mm": _stats((s[1] for s in samples), 1e3),
            "rotation_error_deg": _stats((s[2] for s in samples), 180.0 / np.pi)}


def run(n: int, seed: int, rate: float, duration: float, renderer: str | None = None,
        tuning: str = "thesis", transport_ms: float = TRANSPORT_MS) -> dict:
    """Process ``n`` frames and the filter along the same motions; the summary dict."""
    robot = Robot()
    estimator = MarkerPoseEstimator()
    config = TUNINGS[tuning]
    out = Samples()
    world = World() if renderer is None else World(renderer)
    starts: list[str] = []
    try:
        for motion in motions(seed, duration, robot):
            if len(out.frames) >= n:
                break
            frames = run_vision(world, estimator, motion, rate, n - len(out.frames))
            run_filter(robot, config, motion, frames, transport_ms, out)
            out.frames += frames
            starts.append(motion.start)
    finally:
        world.close()
    frames = out.frames
    near = [f for f in frames if f.distance <= NEAR]
    ok = [f for f in frames if f.ok]
    reasons: dict[str, int] = {}
    for f in frames:
        if not f.ok:
            reasons[f.reason] = reasons.get(f.reason, 0) + 1
    vision = {"latency_ms": _stats(f.latency_ms for f in frames), **_vision_errors(frames),
              "no_detection_reasons": reasons, f"within_{NEAR}m": _vision_errors(near)}
    arrival = _filter_errors(out.at_arrival)
    estimator_summary = {
        "update_ms": _stats(out.update_ms),
        "outcomes": out.outcomes,
        "evaluated_at": "arrival (right after each measurement is applied); "
                        "at_100hz: every 10 ms along the motion from the first measurement",
        "translation_error_mm": arrival["translation_error_mm"],
        "rotation_error_deg": arrival["rotation_error_deg"],
        "raw_translation_error_mm": _stats(f.t_err_mm for f in ok),
        "raw_rotation_error_deg": _stats(f.r_err_deg for f in ok),
        "at_100hz": _filter_errors(out.at_100hz),
        f"within_{NEAR}m": {
            **_filter_errors([s for s in out.at_arrival if s[0] <= NEAR]),
            "raw_translation_error_mm": _stats(f.t_err_mm for f in ok if f.distance <= NEAR),
            "at_100hz": _filter_errors([s for s in out.at_100hz if s[0] <= NEAR]),
        },
    }
    return {
        "config": {
            "n": n, "frames": len(frames), "seed": seed, "renderer": renderer or "World default",
            "image_px": [CAMERA.width, CAMERA.height], "camera_rate_hz": rate,
            "motion_duration_s": duration, "approaches": starts, "joint_state_rate_hz": 1 / DT,
            "tuning": tuning, "r_diag": list(config.r_diag), "q_diag": list(config.q_diag),
            "replay": config.replay,
            "delay": {"model": "exposure -> arrival = measured vision latency of the frame "
                               "+ transport", "transport_ms": transport_ms,
                      "total_ms": _stats(out.delay_ms)},
        },
        "vision": vision,
        "estimator": estimator_summary,
    }


def _fmt(s: dict) -> str:
    return "n/a" if s["median"] is None else f"{s['median']:.3f} / {s['p95']:.3f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=120, help="number of frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=SimNodeConfig().camera_rate,
                   help="camera rate [Hz] (default: the sim node's)")
    p.add_argument("--duration", type=float, default=3.0, help="approach duration [s]")
    p.add_argument("--renderer", choices=("tiny", "egl"), default=None)
    p.add_argument("--tuning", choices=sorted(TUNINGS), default="thesis")
    p.add_argument("--transport-ms", type=float, default=TRANSPORT_MS)
    p.add_argument("--json", type=Path, default=None, help="write the summary here")
    args = p.parse_args(argv)
    s = run(args.n, args.seed, args.rate, args.duration, args.renderer, args.tuning,
            args.transport_ms)
    v, e, c = s["vision"], s["estimator"], s["config"]
    near_v, near_e = v[f"within_{NEAR}m"], e[f"within_{NEAR}m"]
    print(f"{c['frames']} frames at {c['camera_rate_hz']:g} Hz, approaches {c['approaches']}, "
          f"delay {_fmt(c['delay']['total_ms'])} ms (median / p95)")
    print(f"vision    latency {_fmt(v['latency_ms'])} ms, detection rate "
          f"{v['detection_rate']:.3f} (near {near_v['detection_rate'] or 0:.3f})")
    print(f"vision    t err {_fmt(v['translation_error_mm'])} mm, r err "
          f"{_fmt(v['rotation_error_deg'])} deg; near t {_fmt(near_v['translation_error_mm'])} mm")
    print(f"estimator update {_fmt(e['update_ms'])} ms, outcomes {e['outcomes']}")
    print(f"estimator t err at arrival {_fmt(e['translation_error_mm'])} mm (raw "
          f"{_fmt(e['raw_translation_error_mm'])}), at 100 Hz "
          f"{_fmt(e['at_100hz']['translation_error_mm'])} mm")
    print(f"estimator near: at arrival {_fmt(near_e['translation_error_mm'])} mm (raw "
          f"{_fmt(near_e['raw_translation_error_mm'])}), at 100 Hz "
          f"{_fmt(near_e['at_100hz']['translation_error_mm'])} mm")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(s, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
