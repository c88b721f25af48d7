"""End-to-end benchmark: N full grasps (seeds S..S+N-1) through ``launch.py``.

``python -m bench.e2e --n N --seed S --q0 a|b --json PATH [--camera-scale S]
[--ideal | --realism] [--realism-off EFFECT ...] [--no-online-updates]
[--compare-updates]``

Each episode runs the launch CLI in its own subprocess (a clean process tree per
episode; the supervisor inside it stops every service) and reads its ``result.json``.
The JSON written to PATH holds the success rate, a summary per episode and the
aggregates: wall time per episode, grasp-point error |G - g| and estimate error at the
grasp (median, p95), trajectory-update and Kalman-update counts (mean; the thesis reports
about 30 Kalman updates and 17 trajectory updates during T1 on average) and the sim's
deadline misses. In lockstep the episodes run in the deterministic lockstep (``--sync
auto``, issue 19: every rate is reproducible, ``config.deterministic_lockstep``), and the
aggregates count the episodes that were deterministic and those that lost it.

``--ideal``, ``--realism``, ``--realism-off`` and ``--no-online-updates`` go to every
episode's ``launch.py`` (the realism profile of issue 13 is launch.py's default; the
report names the profile that ran, ``config.profile``). ``--compare-updates`` runs the
same seeds twice, with and without the planner's online updates (Sec. 4.3), and writes
both aggregates side by side (``compare``: median |G - g| at the finger closing, the
success rate, the estimate error at planning and at the grasp); each seed runs with and
then without updates, so a run cut short still compares the same seeds.

The report is rewritten after every episode (``"complete": false`` until the last) and
names the commit it ran at (``config.commit``, ``config.dirty``); ``bench.e2e_merge``
joins reports of the same configuration over disjoint seeds (a benchmark longer than
one sitting).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from launcher.cli import DEFAULT_PROFILE
from launcher.profile import parse_effect

ROOT = Path(__file__).resolve().parents[1]
SUMMARY_KEYS = ("success", "reason", "lift_height_m", "held_between_fingers", "T1", "T2", "T3",
                "offline_plan_wall_s", "wall_s", "grasp_point_error_mm",
                "grasp_point_error_closed_mm",
                "estimate_error_at_grasp", "estimate_error_at_plan", "n_kf_updates",
                "n_traj_updates", "n_measurements_T1", "n_traj_updates_T1", "n_traj_updates_T2",
                "deadline_misses", "unsafe_events", "restarts", "run_id",
                "online_update_wall_ms", "observation_moves", "realtime", "sync", "motion",
                "replan")


def _stats(values: list[float]) -> dict:
    vals = [float(v) for v in values if v is not None]
    if not vals:
        return {"n": 0, "median": None, "p95": None, "mean": None}
    a = np.asarray(vals)
    return {"n": len(vals), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "mean": float(a.mean()), "min": float(a.min()), "max": float(a.max())}


def _mean(values: list) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def episode(seed: int, args: argparse.Namespace, out_dir: Path) -> dict:
    """One launch run; returns its summary (from result.json, or the failure)."""
    result_path = out_dir / f"seed{seed}" / "result.json"
    cmd = [sys.executable, "launch.py", "--seed", str(seed), "--q0", args.q0,
           "--camera-scale", str(args.camera_scale), "--mode", args.mode,
           "--sync", getattr(args, "sync", "auto"), "--result", str(result_path)]
    if args.no_rrd:
        cmd.append("--no-rrd")
    cmd += wall_timeout_args(args.wall_timeout_scale)
    cmd += realism_args(args)
    cmd += list(getattr(args, "launch_extra", None) or [])  # e.g. bench.dynamic's --motion
    t0 = time.monotonic()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                              timeout=args.timeout)
        code, tail = proc.returncode, proc.stderr[-1500:]
    except subprocess.TimeoutExpired:
        code, tail = None, "timed out"
    wall = time.monotonic() - t0
    if not result_path.exists():
        return {"seed": seed, "success": False, "returncode": code,
                "reason": f"no result.json: {tail}", "episode_wall_s": wall}
    r = json.loads(result_path.read_text())
    out = {"seed": seed, "returncode": code, "episode_wall_s": wall,
           "result": str(result_path)}
    out.update({k: r.get(k) for k in SUMMARY_KEYS})
    out["steps"] = r.get("service_counters", {}).get("sim", {}).get("steps")
    return out


#: launch.py's wall-clock timeouts [s] (launcher/cli.py defaults), scaled by
#: --wall-timeout-scale: in lockstep they only guard against a hung stack, and on a
#: loaded machine an episode can outlast the interactive defaults (the sim time, which
#: decides the result, is not affected)
LAUNCH_WALL_TIMEOUTS = {"--startup-timeout": 120.0, "--observe-timeout": 60.0,
                        "--plan-timeout": 60.0, "--execute-timeout": 300.0}


def wall_timeout_args(scale: float) -> list[str]:
    """launch.py's wall timeouts times ``scale`` (none passed for scale 1)."""
    if scale == 1.0:
        return []
    return [x for flag, v in LAUNCH_WALL_TIMEOUTS.items() for x in (flag, f"{scale * v:g}")]


def realism_args(args: argparse.Namespace) -> list[str]:
    """The realism options of ``launch.py`` for this benchmark's options."""
    out = [] if args.profile is None else [f"--{args.profile}"]
    if args.realism_off:
        out += ["--realism-off", *args.realism_off]
    if args.no_online_updates:
        out.append("--no-online-updates")
    return out


def aggregate(episodes: list[dict]) -> dict:
    """Success rate and the statistics over the episodes."""
    ok = [e for e in episodes if e.get("success")]
    est = [e.get("estimate_error_at_grasp") or {} for e in episodes]
    est_plan = [e.get("estimate_error_at_plan") or {} for e in episodes]
    return {
        "n": len(episodes),
        "successes": len(ok),
        "success_rate": len(ok) / len(episodes) if episodes else None,
        "episode_wall_s": _stats([e.get("episode_wall_s") for e in episodes]),
        "run_wall_s": _stats([e.get("wall_s") for e in episodes]),
        "grasp_point_error_mm": _stats([e.get("grasp_point_error_mm") for e in episodes]),
        "estimate_error_at_grasp_translation_mm": _stats([x.get("translation_mm")
                                                          for x in est]),
        "estimate_error_at_grasp_rotation_deg": _stats([x.get("rotation_deg") for x in est]),
        "estimate_error_at_plan_translation_mm": _stats([x.get("translation_mm")
                                                         for x in est_plan]),
        "estimate_error_at_plan_rotation_deg": _stats([x.get("rotation_deg")
                                                       for x in est_plan]),
        "T1_s": _stats([e.get("T1") for e in episodes]),
        "offline_plan_wall_s": _stats([e.get("offline_plan_wall_s") for e in episodes]),
        "n_kf_updates_mean": _mean([e.get("n_kf_updates") for e in episodes]),
        "n_measurements_T1_mean": _mean([e.get("n_measurements_T1") for e in episodes]),
        "n_traj_updates_mean": _mean([e.get("n_traj_updates") for e in episodes]),
        "n_traj_updates_T1_mean": _mean([e.get("n_traj_updates_T1") for e in episodes]),
        "thesis_T1_means": {"kalman_updates": 30, "trajectory_updates": 17},
        "deadline_misses_total": sum(e.get("deadline_misses") or 0 for e in episodes),
        "deadline_misses_max": max((e.get("deadline_misses") or 0 for e in episodes),
                                   default=0),
        "unsafe_events_total": sum((e.get("unsafe_events") or {}).get("total") or 0
                                   for e in episodes),
        "episodes_with_unsafe_events": sum(bool((e.get("unsafe_events") or {}).get("total"))
                                           for e in episodes),
        "online_update_wall_ms_median": _stats([(e.get("online_update_wall_ms") or {})
                                                .get("median") for e in episodes]),
        "online_update_wall_ms_p95": _stats([(e.get("online_update_wall_ms") or {})
                                             .get("p95") for e in episodes]),
        "realtime_fresh_torque_ratio": _stats([(e.get("realtime") or {}).get(
            "fresh_torque_ratio") for e in episodes]),
        "realtime_max_lateness_ms": _stats([(e.get("realtime") or {}).get("max_lateness_ms")
                                            for e in episodes]),
        "watchdog_holds_total": sum((e.get("realtime") or {}).get("watchdog_holds") or 0
                                    for e in episodes),
        "episodes_not_holding_real_time": sum((e.get("realtime") or {}).get("held") is False
                                              for e in episodes),
        # issue 19: episodes of the deterministic lockstep, and those that lost it
        "episodes_deterministic": sum((e.get("sync") or {}).get("deterministic") is True
                                      for e in episodes),
        "episodes_sync_not_deterministic": sum(
            bool((e.get("sync") or {}).get("enabled"))
            and (e.get("sync") or {}).get("deterministic") is not True for e in episodes),
        "episodes_with_observation_moves": sum(bool(e.get("observation_moves"))
                                               for e in episodes),
        "observation_moves_total": sum(len(e.get("observation_moves") or [])
                                       for e in episodes),
        "successes_after_observation_moves": sum(bool(e.get("observation_moves"))
                                                 and bool(e.get("success")) for e in episodes),
        "failures": [{"seed": e["seed"], "reason": e.get("reason")} for e in episodes
                     if not e.get("success")],
    }


#: the figures ``--compare-updates`` puts side by side: (name, aggregate key, statistic)
COMPARED = (("success_rate", "success_rate", None),
            ("grasp_point_error_mm_median", "grasp_point_error_mm", "median"),
            ("estimate_error_at_plan_translation_mm_median",
             "estimate_error_at_plan_translation_mm", "median"),
            ("estimate_error_at_plan_rotation_deg_median",
             "estimate_error_at_plan_rotation_deg", "median"),
            ("estimate_error_at_grasp_translation_mm_median",
             "estimate_error_at_grasp_translation_mm", "median"),
            ("estimate_error_at_grasp_rotation_deg_median",
             "estimate_error_at_grasp_rotation_deg", "median"),
            ("n_traj_updates_mean", "n_traj_updates_mean", None))


def compare_updates(with_updates: dict, without: dict) -> dict:
    """name -> {"online_updates": value, "offline_only": value} of ``COMPARED`` from the
    two aggregates (``aggregate``) of the same seeds."""
    def pick(agg: dict, key: str, stat: str | None):
        value = agg.get(key)
        return value.get(stat) if stat is not None and isinstance(value, dict) else value

    return {name: {"online_updates": pick(with_updates, key, stat),
                   "offline_only": pick(without, key, stat)}
            for name, key, stat in COMPARED}


def run_seeds(args: argparse.Namespace, out_dir: Path, label: str = "",
              on_episode=None) -> list[dict]:
    """The episodes of seeds S..S+N-1 with ``args`` (results under ``out_dir``);
    ``on_episode(episodes)`` is called after each one (to write partial results)."""
    episodes = []
    for seed in range(args.seed, args.seed + args.n):
        e = episode(seed, args, out_dir)
        episodes.append(e)
        _print_episode(label, e)
        if on_episode is not None:
            on_episode(episodes)
    return episodes


def _print_episode(label: str, e: dict) -> None:
    print(f"{label}seed {e['seed']}: success={e.get('success')} "
          f"wall={e['episode_wall_s']:.1f} s |G-g|={e.get('grasp_point_error_mm')} "
          f"reason={e.get('reason')}", flush=True)


def update_variants(args: argparse.Namespace
                    ) -> tuple[argparse.Namespace, argparse.Namespace]:
    """``args`` with the online updates on, and with them off (--compare-updates)."""
    return tuple(argparse.Namespace(**{**vars(args), "no_online_updates": off})
                 for off in (False, True))  # type: ignore[return-value]


def run_compared_seeds(args: argparse.Namespace, out_dir: Path, on_episode=None
                       ) -> tuple[list[dict], list[dict]]:
    """Each seed with, then without online updates (interleaved: a run cut short still
    holds pairs of the same seeds); ``on_episode(on, off)`` after each episode."""
    on_args, off_args = update_variants(args)
    on: list[dict] = []
    off: list[dict] = []
    for seed in range(args.seed, args.seed + args.n):
        for episodes, a, sub, label in ((on, on_args, "online_updates", "online updates: "),
                                        (off, off_args, "offline_only", "offline only: ")):
            e = episode(seed, a, out_dir / sub)
            episodes.append(e)
            _print_episode(label, e)
            if on_episode is not None:
                on_episode(on, off)
    return on, off


def source_revision() -> dict:
    """The commit the benchmark ran at and whether the tree had local changes."""
    def git(*cmd: str) -> str:
        try:
            return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True,
                                  timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    return {"commit": git("rev-parse", "HEAD") or None,
            "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}


def build_report(config: dict, episodes: list[dict], off: list[dict] | None = None,
                 complete: bool = True) -> dict:
    """The JSON report: aggregates and episodes (with ``off``: the --compare-updates
    form, ``episodes`` then being the runs with online updates)."""
    if off is None:
        return {"config": config, "complete": complete, **aggregate(episodes),
                "episodes": episodes}
    agg_on, agg_off = aggregate(episodes), aggregate(off)
    return {"config": config, "complete": complete,
            "compare": compare_updates(agg_on, agg_off),
            "online_updates": {**agg_on, "episodes": episodes},
            "offline_only": {**agg_off, "episodes": off}}


def build_parser() -> argparse.ArgumentParser:
    """The options of ``python -m bench.e2e``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=4, help="episodes")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--q0", choices=("a", "b"), default="a")
    p.add_argument("--json", required=True, help="output JSON path")
    p.add_argument("--camera-scale", type=float, default=1.0)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--sync", choices=("auto", "on", "off"), default="auto",
                   help="launch.py --sync: auto = the deterministic lockstep in lockstep "
                        "(issue 19), so that every rate is reproducible")
    p.add_argument("--timeout", type=float, default=1800.0, help="[s wall] per episode")
    p.add_argument("--wall-timeout-scale", type=float, default=3.0,
                   help="launch.py's wall timeouts times this (lockstep: a hung-stack "
                        "guard, not part of the result)")
    p.add_argument("--out", default=None, help="folder of the episodes' results "
                                               "(default: a temporary folder)")
    p.add_argument("--no-rrd", action="store_true", help="no Rerun recordings")
    profile = p.add_mutually_exclusive_group()
    profile.add_argument("--ideal", dest="profile", action="store_const", const="ideal",
                         help="launch.py --ideal: every realism effect off")
    profile.add_argument("--realism", dest="profile", action="store_const",
                         const="realism", help="launch.py --realism: the full profile")
    p.add_argument("--realism-off", nargs="+", type=parse_effect, default=[],
                   metavar="EFFECT", help="launch.py --realism-off EFFECT ...")
    p.add_argument("--no-online-updates", action="store_true",
                   help="launch.py --no-online-updates: the offline plan only")
    p.add_argument("--compare-updates", action="store_true",
                   help="run the seeds with and without online updates, side by side")
    p.set_defaults(profile=None)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-e2e-"))
    config = {"n": args.n, "seed": args.seed, "q0": args.q0,
              "camera_scale": args.camera_scale, "mode": args.mode, "out": str(out_dir),
              "sync": args.sync, "deterministic_lockstep": (
                  args.mode == "lockstep" and args.sync in ("auto", "on")),
              "launch_realism_args": realism_args(args),
              "profile": args.profile or DEFAULT_PROFILE,
              "launch_wall_timeouts": wall_timeout_args(args.wall_timeout_scale),
              **source_revision()}
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(report: dict) -> None:
        path.write_text(json.dumps(report, indent=2, default=str) + "\n")

    if args.compare_updates:
        on_args, off_args = update_variants(args)
        config = {**config, "compare_updates": True,
                  "launch_realism_args": {"online_updates": realism_args(on_args),
                                          "offline_only": realism_args(off_args)}}
        on, off = run_compared_seeds(
            args, out_dir, lambda a, b: write(build_report(config, a, b, complete=False)))
        report = build_report(config, on, off)
    else:
        episodes = run_seeds(args, out_dir, on_episode=lambda e: write(
            build_report(config, e, complete=False)))
        report = build_report(config, episodes)
    write(report)
    shown = (report["compare"] if args.compare_updates
             else {k: v for k, v in report.items() if k != "episodes"})
    print(json.dumps(shown, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
