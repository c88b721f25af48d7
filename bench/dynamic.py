"""Dynamic-grasping benchmark (issue 17): N grasps of a moving object through ``launch.py``.

``python -m bench.dynamic --task linear|vary|circular|sinusoid|turntable|still
--speed V [--speed-end V1] [--heading-deg H] --n N --seed S --json PATH [--q0 a|b]
[--ideal | --realism] [--track-motion auto|on|off]
[--motion-model constant_turn|constant_velocity] [--replan on|off] [--resume]``

The tasks follow the field's dynamic-grasping benchmark (Akinola et al., IROS 2021;
``models.motion``): the support carries the object along a 1 m path, the heading drawn
from each seed unless ``--heading-deg`` fixes it. Every episode is one ``launch.py
--motion SPEC`` run (``bench.e2e.episode``) with the project's own camera, vision and
estimator (never the truth), the realism profile by default. Success is launch.py's
(held between the fingers and lifted at least 5 cm above the support, stricter than the
benchmark's 3 cm) and fails when the path ended before the fingers closed
(``launcher.motion_eval``).

``--resume`` keeps the episodes already in PATH (the same benchmark and commit; only
``--n`` may grow) and runs the seeds it lacks, so that n = 100 can span sessions.

The JSON written to PATH: ``success_rate`` with its Wilson 95 % interval, the time to
grasp (sim time from the episode's start to the fingers closed: median, p95, mean),
|G - g| at the finger closing, the prediction error 1 s ahead (the median over the
episodes of each episode's median, and the pooled p95), the failures with their reasons,
the episodes, and Columbia's published figures for the same task beside ours
(``COLUMBIA``). Rewritten after every episode (``"complete": false`` until the last).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

from bench.e2e import (
    _print_episode,
    _stats,
    aggregate,
    episode,
    realism_args,
    source_revision,
    wall_timeout_args,
)
from launcher.cli import DEFAULT_PROFILE
from launcher.processes import TRACK_MODELS
from models.motion import KINDS, MotionError, parse_motion

#: Akinola et al., IROS 2021 (dynamic grasping with reachability and motion awareness),
#: as quoted in issue 17: success 0.75-0.95 at 3-5 cm/s, 8.3 s mean time to grasp, the
#: true pose given at 5 Hz (no camera)
COLUMBIA = {"success_rate_range_3_to_5_cm_s": [0.75, 0.95], "time_to_grasp_mean_s": 8.3,
            "pose_input": "ground truth at 5 Hz", "success": "lifted >= 3 cm above start"}
Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """The Wilson score interval of a binomial rate (None for n = 0)."""
    if n <= 0:
        return None
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def motion_spec(task: str, speed: float, speed_end: float | None = None,
                heading_deg: float | None = None) -> str:
    """launch.py's ``--motion`` for the options (checked by ``parse_motion``)."""
    if task == "still":
        spec = "still"
    elif task == "vary":
        if speed_end is None:
            raise MotionError("--task vary needs --speed-end")
        spec = f"vary:{speed:g}-{speed_end:g}"
    else:
        spec = f"{task}:{speed:g}"
    if heading_deg is not None:
        if task == "still":
            raise MotionError("--heading-deg goes with a moving task")
        spec += f":{heading_deg:g}"
    parse_motion(spec)
    return spec


def dynamic_aggregate(episodes: list[dict]) -> dict:
    """bench.e2e's aggregate plus the dynamic figures (module docstring)."""
    agg = aggregate(episodes)
    motion = [e.get("motion") or {} for e in episodes]
    ok = [e for e in episodes if e.get("success")]
    pred = [(m.get("prediction_error_1s_mm") or {}) for m in motion]
    agg.update({
        "success_rate_wilson95": wilson_interval(len(ok), len(episodes)),
        "time_to_grasp_s": _stats([(e.get("motion") or {}).get("time_to_grasp_s")
                                   for e in ok]),
        "prediction_error_1s_mm_median_of_episodes": _stats([p.get("median") for p in pred]),
        "prediction_error_1s_mm_p95_of_episodes": _stats([p.get("p95") for p in pred]),
        "estimate_error_at_plan_moving_mm": _stats([m.get("estimate_error_at_plan_mm")
                                                    for m in motion]),
        "path_ended_before_grasp": sum(bool(m.get("path_ended_before_grasp"))
                                       for m in motion),
        "grasp_point_error_closed_mm": _stats([e.get("grasp_point_error_closed_mm")
                                               for e in episodes]),
        "episodes_replanned": sum(bool((e.get("replan") or {}).get("made")) for e in episodes),
        "replans_refused": sum(bool((e.get("replan") or {}).get("refused")) for e in episodes),
    })
    return agg


def build_parser() -> argparse.ArgumentParser:
    """The options of ``python -m bench.dynamic``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=KINDS, required=True)
    p.add_argument("--speed", type=float, default=0.0, help="[m/s]")
    p.add_argument("--speed-end", type=float, default=None, help="[m/s] vary: after the step")
    p.add_argument("--heading-deg", type=float, default=None,
                   help="fixed heading [deg] (default: drawn from each seed)")
    p.add_argument("--n", type=int, default=10, help="episodes")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--q0", choices=("a", "b"), default="a")
    p.add_argument("--json", required=True, help="output JSON path")
    p.add_argument("--camera-scale", type=float, default=1.0)
    p.add_argument("--track-motion", choices=("auto", "on", "off"), default="auto",
                   help="launch.py --track-motion (auto: on for a moving task)")
    p.add_argument("--motion-model", choices=TRACK_MODELS, default=TRACK_MODELS[0],
                   help="launch.py --motion-model: the estimator's process model")
    p.add_argument("--plan-lead", type=float, default=3.0,
                   help="[s sim] launch.py --plan-lead: 3 s (the realtime lead, room for the "
                        "solve) keeps the time to grasp comparable with a robot that plans "
                        "while time runs, as Columbia's figures do")
    p.add_argument("--replan", choices=("on", "off"), default="on",
                   help="launch.py --replan: re-plan from rest late in the plan lead when "
                        "the grasp-time aim moved (launcher.replan)")
    p.add_argument("--swing-updates", choices=("on", "off"), default="off",
                   help="launch.py --swing-updates: update segment 2 while it runs")
    p.add_argument("--resume", action="store_true",
                   help="keep the episodes of --json (the same benchmark and commit) and "
                        "run only the seeds it lacks")
    p.add_argument("--timeout", type=float, default=1800.0, help="[s wall] per episode")
    p.add_argument("--wall-timeout-scale", type=float, default=3.0)
    p.add_argument("--out", default=None, help="folder of the episodes' results")
    p.add_argument("--no-rrd", action="store_true", help="no Rerun recordings")
    profile = p.add_mutually_exclusive_group()
    profile.add_argument("--ideal", dest="profile", action="store_const", const="ideal")
    profile.add_argument("--realism", dest="profile", action="store_const", const="realism")
    p.set_defaults(profile=None, mode="lockstep", sync="auto", realism_off=[],
                   no_online_updates=False)
    return p


#: config entries a resumed run may change: the episode count and the results' folder
RESUMABLE = ("n", "out")


def _fixed(config: dict) -> dict:
    return {k: v for k, v in config.items() if k not in RESUMABLE}


def resumed_episodes(path: Path, config: dict) -> list[dict]:
    """The episodes of an earlier run of the same benchmark in ``path`` (``--resume``):
    its config must equal ``config`` but for :data:`RESUMABLE` (the same task, seeds'
    start, options and commit), else ValueError; none when the file does not exist."""
    if not path.exists():
        return []
    old = json.loads(path.read_text())
    if (_fixed(old.get("config", {}))
            != _fixed(json.loads(json.dumps(config, default=str)))):
        raise ValueError(f"{path} is another run (config {old.get('config')}); give "
                         "another --json or leave out --resume")
    last = int(config["seed"]) + int(config["n"])
    return [e for e in old.get("episodes", []) if config["seed"] <= int(e["seed"]) < last]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        spec = motion_spec(args.task, args.speed, args.speed_end, args.heading_deg)
    except MotionError as exc:
        print(f"bench.dynamic: {exc}", file=sys.stderr)
        return 2
    args.launch_extra = ["--motion", spec, "--track-motion", args.track_motion,
                         "--motion-model", args.motion_model, "--plan-lead", str(args.plan_lead),
                         "--replan", args.replan, "--swing-updates", args.swing_updates]
    out_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-dyn-"))
    config = {"task": args.task, "motion": spec, "n": args.n, "seed": args.seed,
              "q0": args.q0, "track_motion": args.track_motion,
              "motion_model": args.motion_model, "replan": args.replan,
              "swing_updates": args.swing_updates, "out": str(out_dir),
              "plan_lead_s": args.plan_lead,
              "camera_scale": args.camera_scale, "mode": "lockstep",
              "profile": args.profile or DEFAULT_PROFILE,
              "launch_realism_args": realism_args(args),
              "launch_wall_timeouts": wall_timeout_args(args.wall_timeout_scale),
              "columbia": COLUMBIA, **source_revision()}
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(episodes: list[dict], complete: bool) -> dict:
        episodes = sorted(episodes, key=lambda e: int(e["seed"]))
        report = {"config": config, "complete": complete, **dynamic_aggregate(episodes),
                  "episodes": episodes}
        path.write_text(json.dumps(report, indent=2, default=str) + "\n")
        return report

    try:
        episodes = resumed_episodes(path, config) if args.resume else []
    except ValueError as exc:
        print(f"bench.dynamic: {exc}", file=sys.stderr)
        return 2
    done = {int(e["seed"]) for e in episodes}
    for seed in range(args.seed, args.seed + args.n):
        if seed in done:
            continue
        e = episode(seed, args, out_dir)
        episodes.append(e)
        _print_episode(f"{spec}: ", e)
        write(episodes, complete=False)
    report = write(episodes, complete=True)
    keys = ("n", "successes", "success_rate", "success_rate_wilson95", "time_to_grasp_s",
            "grasp_point_error_mm", "grasp_point_error_closed_mm",
            "prediction_error_1s_mm_median_of_episodes",
            "path_ended_before_grasp", "failures")
    print(json.dumps({k: report[k] for k in keys}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
