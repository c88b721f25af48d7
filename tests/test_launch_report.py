"""What a run shows, from recorded data: the PNG plots of the recorded plan and update
(launcher.report) and the merged, verified recording (common.recording)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.recording import (  # noqa: E402
    APPLICATION_ID,
    Recorder,
    merge_recordings,
    verify_recording,
)
from launcher.report import sample_segments, write_plots  # noqa: E402
from tests.fixtures import launch_recorded  # noqa: E402
from tests.rrd_contents import rrd_contents  # noqa: E402

PNG = b"\x89PNG\r\n\x1a\n"


def test_sampled_segments_cover_each_segment() -> None:
    plan = launch_recorded.plan()
    sampled = sample_segments(plan.segments, 0.05)
    assert set(sampled) == {"approach", "grasp", "retreat", "fingers"}
    for seg in plan.segments:
        t, q, qd, qdd = sampled[seg.name]
        assert t[0] == pytest.approx(seg.t_start)
        assert t[-1] == pytest.approx(seg.t_start + seg.duration, abs=0.05)
        assert q.shape == qd.shape == qdd.shape == (len(t), 7)
        assert np.all(np.isfinite(q))
    # the approach ends where the grasp starts (the plan is continuous)
    assert sampled["approach"][1][-1] == pytest.approx(sampled["grasp"][1][0], abs=1e-3)


def test_plots_of_the_recorded_plan_and_update(tmp_path: Path) -> None:
    obs = launch_recorded.observer()
    plans = [("offline", launch_recorded.plan().segments),
             ("update_50", launch_recorded.update_segments())]
    events = {"Kalman measurement": obs.measurements,
              "trajectory update": [u.valid_from for _, u in obs.traj_updates]}
    written = write_plots(tmp_path / "plots", plans, events)
    names = [p.name for p in written]
    assert names == ["joint_position.png", "joint_velocity.png", "joint_acceleration.png",
                     "fingers.png", "update_timeline.png"]
    for p in written:
        assert p.parent == tmp_path / "plots" and p.stat().st_size > 5000, p
        assert p.read_bytes()[:8] == PNG, p


def test_no_finger_plot_without_a_finger_segment(tmp_path: Path) -> None:
    segs = [s for s in launch_recorded.plan().segments if s.name == "grasp"]
    written = write_plots(tmp_path, [("offline", segs)], {"trajectory update": []})
    assert [p.name for p in written] == ["joint_position.png", "joint_velocity.png",
                                         "joint_acceleration.png", "update_timeline.png"]
    assert all(p.stat().st_size > 0 for p in written)


def write_parts(directory: Path, recording_id: str) -> list[Path]:
    """Two small per-process files of one recording: one from the project's Recorder, one
    straight from a Rerun recording stream."""
    rec = Recorder("sim", directory, recording_id)
    rec.time(0.5)
    rec.transform("world/object", np.eye(4))
    rec.scalars("plots/torque/tau_over_limit", [0.1, 0.2])
    rec.close()
    stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    stream.save(str(directory / "launch.rrd"))
    stream.set_time("sim_time", duration=1.0)
    stream.log("plots/timeline/trajectory_update", rr.Scalars([2.0]))
    stream.log("world/plan/offline/hand_path", rr.LineStrips3D([np.zeros((2, 3))]),
               static=True)
    stream.flush()
    stream.disconnect()
    return sorted(directory.glob("*.rrd"))


def test_merged_recording_verifies_and_holds_both_parts(tmp_path: Path) -> None:
    parts = write_parts(tmp_path / "rrd", "run-test-merge")
    assert [p.name for p in parts] == ["launch.rrd", "sim.rrd"]
    sim_entities, _ = rrd_contents(parts[1])
    launch_entities, _ = rrd_contents(parts[0])
    assert {"/world/object", "/plots/torque/tau_over_limit"} <= sim_entities
    assert {"/plots/timeline/trajectory_update",
            "/world/plan/offline/hand_path"} <= launch_entities
    out = tmp_path / "out" / "run.rrd"
    out.parent.mkdir()
    (tmp_path / "rrd" / "empty.rrd").touch()  # a process that wrote nothing is skipped
    assert merge_recordings(parts + [tmp_path / "rrd" / "empty.rrd"], out)
    assert verify_recording(out)
    entities, ids = rrd_contents(out)
    assert sim_entities | launch_entities <= entities
    assert ids == {"run-test-merge"}  # one recording, as the viewer shows it


def test_nothing_to_merge(tmp_path: Path) -> None:
    (tmp_path / "empty.rrd").touch()
    assert not merge_recordings([tmp_path / "empty.rrd", tmp_path / "missing.rrd"],
                                tmp_path / "run.rrd")
    assert not (tmp_path / "run.rrd").exists()


def test_verify_rejects_what_is_not_a_whole_recording(tmp_path: Path) -> None:
    good = write_parts(tmp_path, "run-test-verify")[1]
    assert verify_recording(good)
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    empty, junk = tmp_path / "empty.rrd", tmp_path / "junk.rrd"
    empty.touch()
    junk.write_bytes(b"not a recording\n")
    for bad in (cut, empty, junk, tmp_path / "missing.rrd"):
        assert not verify_recording(bad), bad.name
