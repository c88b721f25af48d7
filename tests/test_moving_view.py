"""Observation moves for an object that may move (launcher.moving_view): the rough
track's velocity and prediction, the search's memory of views, and the two rules through
the launch loop on a scripted bus (tests/test_launch_episode.py's fakes)."""

from __future__ import annotations

import argparse
from types import SimpleNamespace

import numpy as np
import pytest

from common.convert import matrix_from_pose, pose_from_matrix
from launcher.episode import observe_and_plan
from launcher.moving_view import (
    MIN_TRACK_SPAN_S,
    VIEW_MEMORY_S,
    Looks,
    RoughTrack,
    arrival_lead,
    recent_views,
)
from launcher.observer import Observer
from models.params import SCENARIO
from schemas import topics
from tests.test_launch_episode import ScriptedBus, args, joint_state, launch_recorded, view_reply

V = np.array([0.05, -0.01, 0.0])  # [m/s]


def _H(p) -> np.ndarray:
    H = np.eye(4)
    H[:3, 3] = p
    return H


def _args(**changes: object) -> argparse.Namespace:
    return argparse.Namespace(**{**dict(plan_lead=3.0, settle=0.5, look_after=2.0),
                                 **changes})


def test_the_track_velocity_is_the_least_squares_slope() -> None:
    rng = np.random.default_rng(7)
    track = RoughTrack()
    p0 = np.array([0.5, 0.1, 0.2])
    for t in np.arange(2.0, 3.05, 0.1):
        track.add(t, _H(p0 + V * (t - 2.0) + rng.normal(0.0, 1e-3, 3)))
        track.add(t, _H(p0 + 1.0))  # the same image again: ignored
    assert len(track.stamps) == 11
    v = track.velocity()
    assert v is not None and np.abs(v - V).max() < 5e-3  # [m/s] 1 mm noise over 1 s
    exact = RoughTrack()
    for t in (1.0, 1.3, 1.7):
        exact.add(t, _H(p0 + V * t))
    np.testing.assert_allclose(exact.velocity(), V, atol=1e-12)
    H = exact.predicted(_H(p0 + V * 1.7), 1.7, 4.7)
    np.testing.assert_allclose(H[:3, 3], p0 + V * 4.7, atol=1e-12)


def test_the_track_velocity_is_planar_and_bounded() -> None:
    """v_z is 0 (the support moves in the base plane) and |v| at most MAX_SPEED (a jump
    between markers is not a motion)."""
    from models.motion import MAX_SPEED

    track = RoughTrack()
    for t, p in ((0.0, [0.5, 0.0, 0.2]), (0.3, [0.5, 0.0, 0.23]), (0.6, [0.5, 0.0, 0.26])):
        track.add(t, _H(p))
    np.testing.assert_allclose(track.velocity(), 0.0, atol=1e-12)
    jump = RoughTrack()
    for t, x in ((0.0, 0.5), (0.3, 0.5), (0.6, 1.5)):  # 1 m in 0.3 s
        jump.add(t, _H([x, 0.0, 0.2]))
    assert np.linalg.norm(jump.velocity()) == pytest.approx(MAX_SPEED)


def test_no_velocity_from_a_short_or_sparse_track() -> None:
    track = RoughTrack()
    track.add(1.0, _H([0.5, 0.0, 0.2]))
    track.add(1.2, _H([0.51, 0.0, 0.2]))
    assert track.velocity() is None  # two samples
    track.add(1.0 + 0.9 * MIN_TRACK_SPAN_S, _H([0.52, 0.0, 0.2]))
    assert track.velocity() is None  # three, but shorter than the span
    H = _H([0.5, 0.0, 0.2])
    np.testing.assert_array_equal(track.predicted(H, 1.0, 9.0), H)  # unchanged
    track.add(2.0, _H([np.nan, 0.0, 0.2]))
    assert len(track.stamps) == 3  # a non-finite pose is never stored
    track.clear()
    assert track.velocity() is None and not track.stamps


def test_recent_views_forget_old_ones_but_never_the_current() -> None:
    q = [np.full(7, float(i)) for i in range(4)]
    at = [0.0, 3.0, 6.0, 9.0]
    kept = recent_views(q, at, 9.5)
    assert [k[0] for k in kept] == [2.0, 3.0]  # 9.5 - 6.0 <= 4 s
    assert [k[0] for k in recent_views(q, at, 9.0 + VIEW_MEMORY_S + 1.0)] == [3.0]
    with pytest.raises(ValueError):
        recent_views(q, at[:2], 1.0)


def test_looks_change_nothing_for_a_still_object() -> None:
    looks = Looks(moving=False)
    looks.start(np.zeros(7), 0.0)
    looks.start(np.ones(7), 1.0)  # a start view only once
    est = SimpleNamespace(rough=True, measurement_stamp=1.0,
                          pose_obj_in_base=pose_from_matrix(_H([0.5, 0.0, 0.2])))
    looks.note(est, 0.0)
    assert not looks.track.stamps
    looks.moved(np.ones(7), 20.0)
    H = _H([0.5, 0.0, 0.2])
    pose, taken = looks.request(H, True, 1.0, 100.0, _args())
    assert pose is H and len(taken) == 2  # every view, however old


def test_looks_predict_a_moving_rough_pose_and_forget_old_views() -> None:
    looks = Looks(moving=True)
    looks.start(np.zeros(7), 0.0)
    p0 = np.array([0.4, 0.2, 0.2])
    looks.note(SimpleNamespace(rough=True, measurement_stamp=0.4,
                               pose_obj_in_base=pose_from_matrix(_H(p0))), 0.5)
    assert not looks.track.stamps  # an image from before the look
    for t in (1.0, 1.5, 2.0):
        looks.note(SimpleNamespace(rough=True, measurement_stamp=t,
                                   pose_obj_in_base=pose_from_matrix(_H(p0 + V * t))), 0.5)
    looks.note(SimpleNamespace(rough=False, measurement_stamp=2.2,
                               pose_obj_in_base=pose_from_matrix(_H(p0))), 0.5)  # not rough
    assert len(looks.track.stamps) == 3
    now = 2.1
    pose, taken = looks.request(_H(p0 + V * 2.0), True, 2.0, now, _args())
    lead = arrival_lead(_args())
    assert lead == pytest.approx(3.0 + 2.5 + 0.5 + 1.0)
    np.testing.assert_allclose(pose[:3, 3], p0 + V * (now + lead), atol=1e-12)
    assert len(taken) == 1
    looks.moved(np.ones(7), 5.0)
    assert not looks.track.stamps  # a new look
    _, taken = looks.request(None, False, None, 5.0 + VIEW_MEMORY_S + 0.5, _args())
    assert len(taken) == 1 and taken[0][0] == 1.0  # the start view forgotten


def test_the_launch_loop_sends_the_predicted_rough_pose_for_a_moving_object() -> None:
    """observe_and_plan with motion tracking on: the rough poses of the look give the
    velocity, and the view is asked for the pose predicted to the look from the view."""
    H0 = matrix_from_pose(launch_recorded.observer().first_truth.pose_obj_in_base)

    class Ticking(Observer):
        """Sim time advances 50 ms on every read; while no valid estimate is in, the
        newest is a rough pose of the object moving at V, one image per 0.1 s."""

        def __init__(self) -> None:
            super().__init__()
            self.t = 0.0
            self.state = (0.0, joint_state(SCENARIO.q0_b))

        def sim_time(self) -> float:
            if self.estimate is None or not self.estimate[1]:  # still looking
                self.t += 0.05
                image = round(self.t, 1)
                H = H0.copy()
                H[:3, 3] += V * image
                self.estimate = (self.t, False, SimpleNamespace(
                    pose_obj_in_base=pose_from_matrix(H), rough=True,
                    measurement_stamp=image))
                self.state = (self.t, self.state[1])
            return self.state[0]  # after the view: the scripted bus's time

    obs = Ticking()
    bus = ScriptedBus(obs, [launch_recorded.plan()], view=view_reply(2.2, 0.2))
    result: dict = {}
    observe_and_plan(bus, obs, args(q0="b", observe_timeout=5.0, motion="linear:0.05",
                                    look_after=1.0),
                     "run-x", result, lambda: None)
    view = next(r for k, r in bus.queries if k == topics.VIEW_REQUEST.key)
    assert view.rough
    sent = matrix_from_pose(view.pose_obj_in_base)[:3, 3]
    last = obs.t  # about when the view was asked (the loop read the time once more)
    # the last rough image was at about the end of the 1 s look window; the pose sent is
    # that one predicted by the arrival lead (6.5 s: 33 cm at 5 cm/s)
    lead = arrival_lead(args(q0="b", look_after=1.0))
    expected = H0[:3, 3] + V * (last + lead)
    assert np.abs(sent - expected).max() < V[0] * 0.2  # within 0.2 s of travel
    assert np.linalg.norm(sent - H0[:3, 3] - V * last) > 0.3  # moved on, not the old pose
