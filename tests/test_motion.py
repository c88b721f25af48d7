"""Object motions of a dynamic-grasping task (models.motion, issue 17): the velocity is
the derivative of the offset, the speed along the path is the task's, the path ends at
1 m, each shape keeps its invariant, bad specs are refused, and the path is placed so
that the object is at the episode's reset pose at the meeting time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.grasp_object import random_object_pose
from models.motion import (
    CIRCLE_RADIUS_M,
    KINDS,
    MEET_ARC_MAX_M,
    PATH_LENGTH,
    SINE_AMPLITUDE_M,
    T_MEET_S,
    TURNTABLE_RADIUS_M,
    MotionError,
    MotionTask,
    parse_motion,
)

TASKS = [MotionTask("linear", 0.05, heading=0.7), MotionTask("vary", 0.05, 0.03, 2.0),
         MotionTask("circular", 0.03, heading=-1.0), MotionTask("sinusoid", 0.01, heading=3.0),
         MotionTask("turntable", 0.10, heading=0.3)]


@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.kind)
def test_the_velocity_is_the_derivative_of_the_offset(task: MotionTask) -> None:
    h = 1e-6
    for t in np.linspace(0.1, 0.9 * task.end_time(), 9):
        (d1, y1), (d0, y0) = task.offset(t + h), task.offset(t - h)
        v, w = task.velocity(t)
        assert np.allclose((d1 - d0) / (2 * h), v, atol=1e-6)
        assert (y1 - y0) / (2 * h) == pytest.approx(w, abs=1e-6)


@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.kind)
def test_the_path_is_one_metre_and_then_the_support_stops(task: MotionTask) -> None:
    t_end = task.end_time()
    assert task.arc_length(t_end) == pytest.approx(PATH_LENGTH)
    assert task.arc_length(t_end + 5.0) == PATH_LENGTH
    v, w = task.velocity(t_end + 1.0)
    assert np.all(v == 0.0) and w == 0.0
    assert task.offset(-1.0)[0].tolist() == [0.0, 0.0]


def test_each_shape_keeps_its_invariant() -> None:
    line = MotionTask("linear", 0.05, heading=math.radians(30))
    d, yaw = line.offset(4.0)
    assert np.allclose(d, 0.2 * np.array([math.cos(math.radians(30)),
                                         math.sin(math.radians(30))])) and yaw == 0.0
    assert np.linalg.norm(line.velocity(4.0)[0]) == pytest.approx(0.05)
    vary = MotionTask("vary", 0.05, 0.03)  # the step at VARY_STEP_S = 5 s, at 0.25 m
    assert vary.path_speed(4.99) == 0.05 and vary.path_speed(5.01) == 0.03
    assert vary.arc_length(7.0) == pytest.approx(0.25 + 2.0 * 0.03)
    assert vary.time_at_arc(0.31) == pytest.approx(7.0)
    assert vary.end_time() == pytest.approx(5.0 + 0.75 / 0.03)
    fast = MotionTask("vary", 0.30, 0.10)  # the path ends (3.3 s) before the step
    assert fast.end_time() == pytest.approx(1.0 / 0.30) and fast.path_speed(3.0) == 0.30
    arc = MotionTask("circular", 0.03)
    centre = np.array([0.0, CIRCLE_RADIUS_M])
    for t in (3.0, 11.0, 30.0):
        assert np.linalg.norm(arc.offset(t)[0] - centre) == pytest.approx(CIRCLE_RADIUS_M)
        assert arc.offset(t)[1] == 0.0  # translated, not turned
    sine = MotionTask("sinusoid", 0.01)
    lateral = [sine.offset(t)[0][1] for t in np.linspace(0, 100, 2001)]
    assert max(lateral) == pytest.approx(SINE_AMPLITUDE_M, rel=1e-3)
    table = MotionTask("turntable", 0.10, heading=0.3)
    start = np.array([0.7, 0.1])
    axis = start + TURNTABLE_RADIUS_M * np.array([-math.sin(0.3), math.cos(0.3)])
    for t in (0.5, 2.0, 7.0):
        D = table.displacement(t, start)
        p = (D @ np.array([*start, 0.2, 1.0]))[:2]
        assert np.linalg.norm(p - axis) == pytest.approx(TURNTABLE_RADIUS_M)
        turn = math.atan2(D[1, 0], D[0, 0]) - 0.10 * t / TURNTABLE_RADIUS_M
        assert math.remainder(turn, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        # a point of the plate off the object keeps its distance to the object
        q = (D @ np.array([start[0] + 0.05, start[1], 0.2, 1.0]))[:2]
        assert np.linalg.norm(q - p) == pytest.approx(0.05)


def test_specs_parse_and_bad_ones_are_refused() -> None:
    assert parse_motion("still") == MotionTask()
    t = parse_motion("linear:0.05:90")
    assert t.kind == "linear" and t.speed == 0.05 and t.heading == pytest.approx(math.pi / 2)
    assert parse_motion("vary:0.05-0.03").speed_end == 0.03
    a, b = parse_motion("circular:0.03", seed=1), parse_motion("circular:0.03", seed=1)
    assert a == b and a.heading != parse_motion("circular:0.03", seed=2).heading
    assert {parse_motion(f"{k}:0.02" if k != "vary" else "vary:0.02-0.01").kind
            for k in KINDS} == set(KINDS)
    for bad in ("linear", "linear:fast", "warp:0.1", "linear:-0.1", "linear:5", "vary:0.05",
                "turntable:0"):
        with pytest.raises(MotionError):
            parse_motion(bad)
    with pytest.raises(MotionError):
        MotionTask("linear", 0.05, speed_end=0.03)


def test_the_heading_is_not_tied_to_the_object_pose_of_the_same_seed() -> None:
    """The object's pose (6.3) draws from the plain seed: the heading must not follow
    its x (one stream for both made heading / 2 pi equal the x fraction exactly)."""
    from models.params import SCENARIO

    lo, hi = SCENARIO.object_xyz_min[0], SCENARIO.object_xyz_max[0]
    for seed in range(20):
        x = random_object_pose(seed)[0, 3]
        heading = parse_motion("linear:0.05", seed=seed).heading
        assert abs(heading / (2 * math.pi) - (x - lo) / (hi - lo)) > 1e-6, seed


@pytest.mark.parametrize("task", TASKS + [MotionTask("vary", 0.10, 0.0, 1.0)],
                         ids=lambda t: f"{t.kind}-{t.speed}")
def test_time_at_arc_inverts_the_arc_length(task: MotionTask) -> None:
    for t in np.linspace(0.0, min(task.end_time(), 20.0), 13)[:-1]:
        if task.path_speed(t) == 0.0:  # stopped (vary to 0): s no longer tells the time
            continue
        assert task.time_at_arc(task.arc_length(t)) == pytest.approx(t, abs=1e-9)
    assert task.time_at_arc(-0.1) == 0.0
    assert task.time_at_arc(2 * PATH_LENGTH) == task.time_at_arc(PATH_LENGTH)
    assert MotionTask().time_at_arc(0.3) == 0.0


@pytest.mark.parametrize("task", TASKS + [MotionTask("linear", 0.2, heading=-2.0)],
                         ids=lambda t: f"{t.kind}-{t.speed}")
def test_the_object_started_there_is_at_the_reset_pose_at_the_meeting_time(
        task: MotionTask) -> None:
    H_meet = random_object_pose(7)
    H0 = task.start_transform(H_meet)
    t_m = task.meeting_time()
    assert task.arc_length(t_m) == pytest.approx(
        min(MEET_ARC_MAX_M, task.arc_length(T_MEET_S)))
    assert np.allclose(task.displacement(t_m, H0[:2, 3]) @ H0, H_meet, atol=1e-12)
    assert not np.allclose(H0[:3, 3], H_meet[:3, 3])  # it does start elsewhere
    assert H0[2, 3] == pytest.approx(H_meet[2, 3])  # planar: the same height
    assert np.allclose(H0[:3, :3] @ H0[:3, :3].T, np.eye(3), atol=1e-12)


def test_the_meeting_time_is_six_seconds_unless_that_is_past_mid_path() -> None:
    assert MotionTask("linear", 0.05).meeting_time() == pytest.approx(T_MEET_S)
    # 0.2 m/s covers 1.2 m in 6 s: the meeting point is the middle of the path
    assert MotionTask("linear", 0.2).meeting_time() == pytest.approx(MEET_ARC_MAX_M / 0.2)


def test_the_still_task_keeps_the_reset_pose() -> None:
    H = random_object_pose(3)
    H0 = MotionTask().start_transform(H)
    assert np.array_equal(H0, H) and H0 is not H
    with pytest.raises(MotionError):
        MotionTask().start_transform(np.eye(3))


def test_the_episode_task_keeps_the_path_clear_of_the_base() -> None:
    """At 10 cm/s the start is 0.5 m back along the path: drawn headings that bring
    the path within MIN_BASE_DISTANCE_M of the base axis are drawn again (the same
    stream, so the first clear one is reproducible); a given heading and a still task
    are kept; the heading of a clear first draw is parse_motion's."""
    from models.grasp_object import random_object_pose
    from models.motion import MIN_BASE_DISTANCE_M, _path_clearance, episode_task

    redrawn = 0
    for seed in range(30):
        H = random_object_pose(seed)
        first = parse_motion("linear:0.10", seed)
        task = episode_task("linear:0.10", seed, H)
        assert _path_clearance(task, H) >= MIN_BASE_DISTANCE_M
        if _path_clearance(first, H) >= MIN_BASE_DISTANCE_M:
            assert task == first
        else:
            redrawn += 1
        assert episode_task("linear:0.10", seed, H) == task  # deterministic
    assert redrawn > 0  # the rule is exercised (seeds 0-29 at 10 cm/s)
    H = random_object_pose(0)
    given = episode_task("linear:0.10:180", 0, H)
    assert given == parse_motion("linear:0.10:180", 0)
    assert episode_task("still", 0, H) == parse_motion("still", 0)


def test_the_path_clearance_is_the_least_distance_from_the_base_axis() -> None:
    from models.motion import _path_clearance

    H = np.eye(4)
    H[:3, 3] = [0.5, 0.0, 0.2]
    task = MotionTask("linear", 0.05, None, math.pi / 2)  # along +y through (0.5, 0)
    assert _path_clearance(task, H) == pytest.approx(0.5, abs=1e-9)
    towards = MotionTask("linear", 0.05, None, math.pi)  # along -x: starts 0.3 m behind
    # it meets H at 0.3 m of arc; it ends 0.7 m on, at x = -0.2: it passed the axis
    assert _path_clearance(towards, H) == pytest.approx(0.0, abs=0.006)
