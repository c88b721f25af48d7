"""The pure parts of the deterministic lockstep (issue 19, common/sync.py): the progress
gate and the schedule of due frames."""

from __future__ import annotations

import threading
import time

import pytest

from common.sync import (
    SIM_START_EPISODE,
    FrameSchedule,
    ProgressGate,
    SyncConfig,
    SyncError,
    after_first_reset,
)


def test_gate_reaches_a_stamp_only_in_its_episode_or_after_it() -> None:
    gate = ProgressGate()
    assert not gate.reached(2, 0.0)  # nothing reported yet
    gate.advance(2, 1.5)
    assert gate.reached(2, 1.5) and gate.reached(2, 1.0)
    assert not gate.reached(2, 1.501)
    assert gate.reached(1, 99.0)  # the producer is past the consumer's whole episode
    assert not gate.reached(3, 0.0)  # a later episode has not begun for the producer
    gate.advance(2, 1.2)  # progress never goes back
    assert gate.reached(2, 1.5)


def test_gate_counts_stale_progress_and_honours_final() -> None:
    gate = ProgressGate()
    gate.advance(3, 0.4)
    gate.advance(2, 9.0)  # of the episode before: stale
    assert gate.counters["sync_stale_progress"] == 1
    assert not gate.reached(3, 9.0)
    gate.advance(3, 0.5, final=True)
    assert gate.reached(3, 1e6)
    gate.advance(4, 0.0)  # a new episode starts without the final flag
    assert not gate.reached(4, 0.01)


def test_gate_wait_returns_when_another_thread_advances() -> None:
    gate = ProgressGate()
    gate.advance(2, 0.0)
    threading.Timer(0.1, gate.advance, args=(2, 0.3)).start()
    t0 = time.monotonic()
    assert gate.wait(2, 0.25, timeout=5.0)
    assert 0.05 < time.monotonic() - t0 < 4.0
    assert gate.counters["sync_waits"] == 1 and gate.counters["sync_timeouts"] == 0


def test_gate_wait_times_out_counted_and_stops_on_request() -> None:
    gate = ProgressGate()
    assert not gate.wait(2, 1.0, timeout=0.05)
    assert gate.counters["sync_timeouts"] == 1
    stop = threading.Event()
    stop.set()
    t0 = time.monotonic()
    assert not gate.wait(2, 1.0, timeout=10.0, stop=stop)
    assert time.monotonic() - t0 < 1.0
    assert gate.counters["sync_timeouts"] == 1  # a stop is not a timeout


def test_frame_schedule_releases_and_due_times() -> None:
    sched = FrameSchedule(latency=0.05)
    sched.on_joint_state(2, 0.000, 0)
    sched.on_joint_state(2, 0.024, 1)  # frame 1 released at 24 ms
    sched.on_joint_state(2, 0.025, 1)
    sched.on_joint_state(2, 0.124, 2)
    assert sched.due(1) == pytest.approx(0.074) and sched.due(2) == pytest.approx(0.174)
    assert sched.due(3) is None and sched.due(0) is None
    assert sched.due_by(0.073) == 0
    assert sched.due_by(0.074) == 1  # due exactly at this stamp (float slack)
    assert sched.due_by(0.2) == 2
    # a jump of the count (a state lost on the way) releases all frames at that stamp
    sched.on_joint_state(2, 0.300, 4)
    assert sched.due(3) == sched.due(4) == pytest.approx(0.35)
    # a new episode starts from no frame
    sched.on_joint_state(3, 0.000, 0)
    assert sched.due(1) is None and sched.due_by(10.0) == 0


def test_settings_are_checked() -> None:
    with pytest.raises(SyncError):
        SyncConfig(enabled=True, timeout=0.0)
    with pytest.raises(SyncError):
        FrameSchedule(latency=0.0)
    assert not after_first_reset(SIM_START_EPISODE)
    assert after_first_reset(SIM_START_EPISODE + 1)


def test_feedback_as_of_a_sim_time_waits_for_every_revision_taken_by_then() -> None:
    from services.planner.online_feedback import SyncFeedback

    fb = SyncFeedback()
    fb.sent(1, 0.33)  # the plan, taken at 0.33 s
    fb.add(0.33, 1, 1, handled=1)
    fb.sent(2, 0.43)
    assert fb.at(0.40, timeout=0.05) == ((1, 1), True)  # 2 is not due yet
    got, complete = fb.at(0.45, timeout=0.05)  # 2 is due, but not answered
    assert not complete and got == (1, 1)
    fb.sent(3, 0.53)
    threading.Timer(0.1, fb.add, args=(0.53, 1, 3), kwargs={"handled": 3}).start()
    fb.add(0.43, 1, 2, handled=2)  # 2 rejected: accepted stays 1
    assert fb.at(0.50, timeout=5.0) == ((1, 2), True)  # the answer at 0.53 is later
    assert fb.at(0.60, timeout=5.0) == ((1, 3), True)
    fb.reset()
    assert fb.at(1.0, timeout=0.05) == (None, True)


def test_feedback_of_one_step_is_its_last_answer() -> None:
    from services.planner.online_feedback import SyncFeedback

    fb = SyncFeedback()
    fb.add(0.43, 1, 2, handled=2)
    fb.add(0.43, 3, 3, handled=3)  # two revisions taken at the same step, in order
    assert fb.at(0.43, timeout=0.05) == ((3, 3), True)
