"""The launcher's moving-object decisions (issue 17), on recorded-like data, no processes:
the command line, the process table, when to plan, the motion block of the result and
the benchmark's end-of-path rule; bench.dynamic's interval and task grammar."""

from __future__ import annotations

import argparse
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from bench.dynamic import motion_spec, wilson_interval
from common.convert import pose_from_matrix
from launcher.cli import build_parser
from launcher.motion_eval import apply_end_of_path, motion_block, prediction_errors
from launcher.plan_timing import (
    PLAN_VELOCITY_WAIT_S,
    TURN_VISIBLE_RADPS,
    PlanReadiness,
    turning_visibly,
    velocity_std,
)
from launcher.processes import TRACK_Q_LINEAR_ACCELERATION, process_table, track_motion
from models.grasp_object import random_object_pose
from models.motion import MotionError, episode_task, parse_motion
from schemas.perception import ObjectPoseEstimate


def _args(*argv: str) -> argparse.Namespace:
    args = build_parser().parse_args(list(argv))
    args.rrd_dir = None
    args.access_control = False
    return args


def _cmd(table, service: str) -> tuple[str, ...]:
    return next(s.args for s in table if s.name == service)


def test_motion_goes_to_the_sim_and_tracking_to_the_estimator_and_planner() -> None:
    table = process_table("r", 7447, _args("--motion", "linear:0.05:30"))
    sim = _cmd(table, "sim")
    assert sim[sim.index("--motion") + 1] == "linear:0.05:30"
    est = _cmd(table, "estimator")
    assert est[est.index("--motion-model") + 1] == "constant_turn"  # the default
    assert float(est[est.index("--q-linear-acceleration") + 1]) == TRACK_Q_LINEAR_ACCELERATION
    assert "--moving-target" in _cmd(table, "planner")
    table = process_table("r", 7447, _args("--motion", "circular:0.03", "--motion-model",
                                           "constant_velocity"))
    est = _cmd(table, "estimator")
    assert est[est.index("--motion-model") + 1] == "constant_velocity"
    still = process_table("r", 7447, _args())
    assert "--motion" not in _cmd(still, "sim")
    assert "--motion-model" not in _cmd(still, "estimator")
    assert "--moving-target" not in _cmd(still, "planner")
    # segment-2 updates: off by default, on only for a tracked moving object
    assert "--swing-updates" not in _cmd(table, "planner")
    swing = _args("--motion", "linear:0.05", "--swing-updates", "on")
    assert "--swing-updates" in _cmd(process_table("r", 7447, swing), "planner")
    still_swing = process_table("r", 7447, _args("--swing-updates", "on"))
    assert "--swing-updates" not in _cmd(still_swing, "planner")
    # the moving pipeline on a still object, and a moving object without it
    assert track_motion(_args("--track-motion", "on"))
    assert not track_motion(_args("--motion", "circular:0.03", "--track-motion", "off"))


def test_a_bad_motion_is_refused_by_the_command_line(capsys) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--motion", "warp:0.1"])
    assert "unknown motion" in capsys.readouterr().err


def _estimate(v_std: float | None):
    if v_std is None:
        return SimpleNamespace(motion_covariance=None)
    cov = np.eye(12) * 1e-6
    cov[6:9, 6:9] = np.diag([v_std ** 2, (0.5 * v_std) ** 2, 1e-8])
    return SimpleNamespace(motion_covariance=cov.ravel().tolist())


def test_a_turning_estimate_is_settled_given_its_turn_rate() -> None:
    """The velocity std of a constant-turn estimate is conditional on its turn rate: a
    velocity spread only along the direction the unknown turn moves it (correlated with
    the turn rate) counts as settled; an uncorrelated one does not."""
    H = random_object_pose(3)
    cov = np.eye(12) * 1e-6
    v_perp = np.array([0.0, 1.0, 0.0])  # the turn of v = [0.05, 0, 0] moves it along y
    s_w, s_v = 0.5, 0.025  # [rad/s], [m/s]: the marginal std along y is 25 mm/s
    cov[6:9, 6:9] += np.outer(v_perp, v_perp) * s_v ** 2
    row = np.zeros(13)
    row[6:9] = 0.999 * s_v * s_w * v_perp  # correlation 0.999 with the turn rate
    row[12] = s_w ** 2
    est = ObjectPoseEstimate(pose_obj_in_base=pose_from_matrix(H), covariance=cov[:6, :6],
                             age_of_last_measurement=0.0, linear_velocity=[0.05, 0.0, 0.0],
                             angular_velocity=[0.0] * 3, motion_covariance=cov,
                             turn_rate=0.0, turn_covariance=row.tolist())
    assert velocity_std(est) < 0.002  # sqrt(1 - 0.999^2) 25 mm/s = 1.1 mm/s
    plain = est.model_copy(update={"turn_rate": None, "turn_covariance": None})
    assert velocity_std(plain) == pytest.approx(s_v, rel=1e-2)  # the marginal
    row[6:9] = 0.0
    loose = est.model_copy(update={"turn_covariance": row.tolist()})
    assert velocity_std(loose) == pytest.approx(s_v, rel=1e-2)


def test_a_visibly_turning_object_waits_for_its_turn() -> None:
    """The std given the turn rate settles first; a turn rate above TURN_VISIBLE_RADPS
    makes the launcher wait for the marginal std as well (up to the cap)."""
    H = random_object_pose(3)
    cov = np.eye(12) * 1e-6
    v_perp = np.array([0.0, 1.0, 0.0])
    cov[6:9, 6:9] += np.outer(v_perp, v_perp) * 0.025 ** 2  # marginal 25 mm/s
    row = np.zeros(13)
    row[6:9] = 0.999 * 0.025 * 0.5 * v_perp  # given the turn: 1.1 mm/s
    row[12] = 0.25

    def estimate(rate: float) -> ObjectPoseEstimate:
        return ObjectPoseEstimate(pose_obj_in_base=pose_from_matrix(H),
                                  covariance=cov[:6, :6], age_of_last_measurement=0.0,
                                  linear_velocity=[0.05, 0.0, 0.0], angular_velocity=[0.0] * 3,
                                  motion_covariance=cov, turn_rate=rate,
                                  turn_covariance=row.tolist())

    straight, turning = estimate(0.5 * TURN_VISIBLE_RADPS), estimate(-2.0 * TURN_VISIBLE_RADPS)
    assert not turning_visibly(straight) and turning_visibly(turning)
    assert PlanReadiness(max_std=0.01).ready(1.0, straight)
    r = PlanReadiness(max_std=0.01)
    assert not r.ready(1.0, turning)
    assert not r.ready(1.0 + PLAN_VELOCITY_WAIT_S - 0.01, turning)
    assert r.ready(1.0 + PLAN_VELOCITY_WAIT_S, turning)  # the cap
    assert not turning_visibly(_estimate(0.02))  # no turn rate at all


def test_a_moving_object_is_planned_on_once_its_velocity_settled() -> None:
    assert velocity_std(_estimate(None)) is None
    assert velocity_std(_estimate(0.02)) == pytest.approx(0.02)
    r = PlanReadiness(max_std=0.01)
    assert r.ready(0.3, _estimate(None))  # a still filter: at once, as the thesis
    r = PlanReadiness(max_std=0.01)
    assert not r.ready(0.3, _estimate(0.05))
    assert not r.ready(1.0, _estimate(0.011))
    assert r.ready(1.1, _estimate(0.009))
    # never settling: plan anyway PLAN_VELOCITY_WAIT_S after the first valid estimate
    r = PlanReadiness(max_std=0.01)
    assert not r.ready(0.5, _estimate(0.05))
    assert not r.ready(0.5 + PLAN_VELOCITY_WAIT_S - 0.01, _estimate(0.05))
    assert r.ready(0.5 + PLAN_VELOCITY_WAIT_S, _estimate(0.05))
    r.restart()  # a new view: the wait starts again
    assert not r.ready(10.0, _estimate(0.05))


def _moving_logs(bias: tuple[float, float, float] = (0.0, 0.0, 0.0), t_end: float = 6.0):
    """Logs of a linear motion at 5 cm/s, the estimates off by ``bias`` [m/s]."""
    v, bias = np.array([0.05, 0.0, 0.0]), np.asarray(bias)
    H0 = random_object_pose(4)
    est, vel, truth = [], [], []
    for t in np.arange(0.0, t_end, 0.05):
        H = H0.copy()
        H[:3, 3] += v * t
        truth.append((float(t), H))
        est.append((float(t), H.copy()))
        vel.append((float(t), v + bias, np.zeros(3), 0.0))
    return est, vel, truth


def test_the_prediction_error_is_that_of_the_velocity_over_the_horizon() -> None:
    est, vel, truth = _moving_logs()
    assert max(prediction_errors(est, vel, truth, t_until=6.0)) < 1e-12
    est, vel, truth = _moving_logs(bias=(0.0, 0.004, 0.0))
    errors = prediction_errors(est, vel, truth, t_until=4.0)
    assert np.allclose(errors, 0.004)  # 4 mm/s off for 1 s
    assert len(errors) == len([t for t, *_ in est if t + 1.0 <= 4.0 + 1e-9])


def test_the_prediction_error_uses_the_estimated_turn_rate() -> None:
    """On an arc (3 cm/s, 0.25 m) with exact estimates: the logged turn rate makes the
    1 s prediction exact; logged as 0 it is the chord's error (1.8 mm)."""
    H0 = random_object_pose(4)
    speed, r = 0.03, 0.25
    est, truth, turning, straight = [], [], [], []
    for t in np.arange(0.0, 4.0, 0.05):
        a = speed * float(t) / r
        H = H0.copy()
        H[:3, 3] += [r * np.sin(a), r * (1.0 - np.cos(a)), 0.0]
        v = speed * np.array([np.cos(a), np.sin(a), 0.0])
        truth.append((float(t), H))
        est.append((float(t), H.copy()))
        turning.append((float(t), v, np.zeros(3), speed / r))
        straight.append((float(t), v, np.zeros(3), 0.0))
    assert max(prediction_errors(est, turning, truth, t_until=4.0)) < 1e-9
    chord = prediction_errors(est, straight, truth, t_until=4.0)
    assert np.allclose(chord, r * (1.0 - np.cos(speed / r)), atol=1e-4)  # 1.8 mm


def _plan(t_grasp: float):
    return SimpleNamespace(segments=[SimpleNamespace(name="approach", t_start=1.0,
                                                     duration=t_grasp - 1.0),
                                     SimpleNamespace(name="grasp", t_start=t_grasp,
                                                     duration=0.5)])


def test_the_motion_block_and_the_end_of_path_rule() -> None:
    est, vel, truth = _moving_logs()
    obs = SimpleNamespace(lock=threading.Lock(), estimate_log=est, velocity_log=vel,
                          truth_log=truth)
    H_est = truth[20][1].copy()
    H_est[0, 3] += 0.002
    block = motion_block("linear:0.05:90", 3, random_object_pose(3), _plan(7.0), obs, H_est,
                         t_est=1.0)
    assert block["kind"] == "linear" and block["heading_deg"] == pytest.approx(90.0)
    assert block["path_end_s"] == pytest.approx(20.0)
    assert block["time_to_grasp_s"] == pytest.approx(7.5)
    assert block["path_ended_before_grasp"] is False
    assert block["prediction_error_1s_mm"]["median"] == pytest.approx(0.0, abs=1e-9)
    assert block["estimate_error_at_plan_mm"] == pytest.approx(2.0, abs=1e-6)
    result = {"success": True, "motion": block}
    apply_end_of_path(result)
    assert result["success"] is True
    late = motion_block("linear:0.2:90", 3, random_object_pose(3), _plan(6.0),
                        obs)  # the path ends at 5 s
    assert late["path_ended_before_grasp"] is True
    result = {"success": True, "motion": late}
    apply_end_of_path(result)
    assert result["success"] is False and result["reason"].startswith("end of path")


def test_the_heading_of_the_result_is_the_sims_draw() -> None:
    obs = SimpleNamespace(lock=threading.Lock(), estimate_log=[], velocity_log=[],
                          truth_log=[])
    redrawn = 0
    for seed in range(12):  # some of them redraw the heading for the base clearance
        H = random_object_pose(seed)
        block = motion_block("linear:0.10", seed, H, _plan(6.0), obs)
        assert block["heading_deg"] == pytest.approx(math.degrees(
            episode_task("linear:0.10", seed, H).heading))
        redrawn += episode_task("linear:0.10", seed, H) != parse_motion("linear:0.10", seed)
    assert redrawn > 0  # (the sim's own draw: tests/test_support_motion.py)


def test_wilson_interval() -> None:
    lo, hi = wilson_interval(95, 100)
    assert lo == pytest.approx(0.8883, abs=1e-3) and hi == pytest.approx(0.9785, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(10, 10)[0] == pytest.approx(0.7225, abs=1e-3)
    assert wilson_interval(0, 0) is None


def test_bench_dynamic_builds_the_motion_spec_of_launch() -> None:
    assert motion_spec("linear", 0.05) == "linear:0.05"
    assert motion_spec("vary", 0.05, 0.03) == "vary:0.05-0.03"
    assert motion_spec("turntable", 0.1, heading_deg=45) == "turntable:0.1:45"
    assert motion_spec("still", 0.0) == "still"
    with pytest.raises(MotionError):
        motion_spec("vary", 0.05)
    with pytest.raises(MotionError):
        motion_spec("linear", 0.0)


def test_bench_dynamic_resumes_only_the_same_benchmark(tmp_path) -> None:
    """--resume keeps an earlier file's episodes of the seeds asked for when only n and
    the results' folder differ; another task, option or commit is refused."""
    import json

    from bench.dynamic import resumed_episodes

    config = {"task": "linear", "seed": 100, "n": 3, "out": "/a", "commit": "abc",
              "replan": "on"}
    path = tmp_path / "d.json"
    assert resumed_episodes(path, config) == []  # nothing to resume
    path.write_text(json.dumps({"config": config, "episodes": [
        {"seed": 100, "success": True}, {"seed": 101, "success": False},
        {"seed": 102, "success": True}]}))
    more = {**config, "n": 10, "out": "/b"}
    assert [e["seed"] for e in resumed_episodes(path, more)] == [100, 101, 102]
    fewer = {**config, "n": 2}
    assert [e["seed"] for e in resumed_episodes(path, fewer)] == [100, 101]
    for changed in ({"commit": "def"}, {"replan": "off"}, {"seed": 101}):
        with pytest.raises(ValueError, match="another run"):
            resumed_episodes(path, {**config, **changed})
