"""The fault matrix end to end (``launch.py --inject FAULT@T``, grammar in common/faults.py):
kill -9 of each service mid-approach, dropped frames, false detections, occlusion, failing,
stale, reordered and duplicated online updates. Each run is one grasp at half camera
resolution; every run must end with 0 unsafe commands and no process left over."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from launcher.cli import parse_inject  # noqa: E402
from launcher.processes import SERVICES, free_port, process_table  # noqa: E402
from launcher.viewer import start_viewer  # noqa: E402


def test_parse_inject() -> None:
    f = parse_inject("kill:vision@4.0")
    assert (f.kind, f.target, f.t0, f.service) == ("kill", "vision", 4.0, "launch")
    for bad in ("kill:vision", "kill:nobody@1", "boom:vision@1", "kill:vision@-1",
                "kill:vision@x", "drop:1.5@1-2", "occlude:3@1-2", "drop@3-2"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_inject(bad)


def test_service_faults_are_handed_to_the_service_that_carries_them_out() -> None:
    args = argparse.Namespace(mode="lockstep", camera_scale=0.5, camera_rate=10.0,
                              rrd_dir=None, inject=[parse_inject(s) for s in (
                                  "kill:vision@4", "drop:0.5@3-6", "false@2-3",
                                  "update_duplicate@0")])
    table = {s.name: s.args for s in process_table("r", 7447, args)}
    assert table["sim"][-2:] == ("--fault", "drop:0.5@3-6")
    assert table["vision"][-2:] == ("--fault", "false:0.5@2-3")
    assert table["planner"][-2:] == ("--fault", "update_duplicate@0")
    assert "--fault" not in table["controller"] and "--fault" not in table["estimator"]


def _launch(tmp_path: Path, *inject: str, seed: int = 0) -> tuple[dict, int]:
    """One grasp at half camera resolution with the faults injected; (result, exit code)."""
    result = tmp_path / "result.json"
    proc = subprocess.run(
        [sys.executable, "launch.py", "--seed", str(seed), "--camera-scale", "0.5",
         "--no-rrd", "--result", str(result), "--inject", *inject],
        cwd=ROOT, capture_output=True, text=True, timeout=280)
    assert result.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(result.read_text()), proc.returncode


def _restarts(**counts: int) -> dict:
    return {s: counts.get(s, 0) for s in SERVICES}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("service", ["vision", "estimator", "planner"])
def test_perception_or_planner_killed_mid_approach_is_restarted_and_grasp_succeeds(
        tmp_path: Path, service: str) -> None:
    """kill -9 at sim 4.0 s (the plan starts ~3 s after the estimate is valid, so this is
    early in T1): restarted once, no unsafe command, the run completes; the estimate /
    the plan keep their last values meanwhile and suffice, so the grasp succeeds."""
    r, code = _launch(tmp_path, f"kill:{service}@4.0")
    assert [f["fault"] for f in r["faults_injected"]] == [f"kill:{service}@4"]
    fault = r["faults_injected"][0]
    assert 4.0 <= fault["t_sim"] < 4.5 and "wall_time" in fault
    assert r["restarts"] == _restarts(**{service: 1})
    assert r["unsafe_commands"] == 0
    assert r["alive_after_stop"] == []
    assert r["success"] is True, r.get("reason")
    assert code == 0


@pytest.mark.timeout(300)
def test_controller_killed_mid_approach_the_robot_is_held_or_grasps(tmp_path: Path) -> None:
    """kill -9 of the controller: restarted; either the grasp completes or the arm is held
    where it was (no fall, no unsafe command reaches the sim)."""
    r, code = _launch(tmp_path, "kill:controller@4.0")
    assert r["restarts"] == _restarts(controller=1)
    assert r["unsafe_commands"] == 0 and r["alive_after_stop"] == []
    if not r["success"]:
        assert "kill:controller@4" in r["reason"]
        assert abs(r["lift_height_m"]) < 0.01  # the object was not knocked over / dragged
        assert code == 1


@pytest.mark.timeout(300)
def test_sim_killed_ends_the_episode_as_lost(tmp_path: Path) -> None:
    """kill -9 of the sim: the physics state is gone; the run ends with that reason,
    the restart is counted, nothing is left running."""
    r, code = _launch(tmp_path, "kill:sim@4.0")
    assert r["success"] is False and code == 1
    assert "physics state is lost" in r["reason"]
    assert r["restarts"]["sim"] == 1
    assert r["unsafe_commands"] == 0 and r["alive_after_stop"] == []


def _counter(r: dict, service: str, name: str) -> int:
    return int(r["service_counters"].get(service, {}).get(name, 0))


@pytest.mark.timeout(300)
def test_half_of_the_camera_frames_dropped(tmp_path: Path) -> None:
    """50 % of the frames dropped for the whole episode: fewer Kalman updates, the grasp
    still succeeds."""
    r, code = _launch(tmp_path, "drop:0.5@0")
    assert r["success"] is True and code == 0, r.get("reason")
    dropped = _counter(r, "sim", "frames_dropped_fault")
    assert dropped > 20
    assert r["unsafe_commands"] == 0


@pytest.mark.timeout(300)
def test_false_detections_are_rejected(tmp_path: Path) -> None:
    """Half of the detections during the approach replaced by false ones 5-50 cm away:
    the estimator rejects them and the grasp succeeds with a small estimate error."""
    r, code = _launch(tmp_path, "false:0.5@0")
    assert r["success"] is True and code == 0, r.get("reason")
    injected = _counter(r, "vision", "false_detections_injected")
    assert injected > 5
    assert _counter(r, "estimator", "measurements_gated") >= injected * 0.9
    assert r["estimate_error_at_grasp"]["translation_mm"] < 5.0
    assert r["unsafe_commands"] == 0


@pytest.mark.timeout(300)
def test_markers_occluded_for_one_second(tmp_path: Path) -> None:
    """The object is hidden from the camera for 1 s early in the approach: the estimate
    keeps its last value, the grasp succeeds."""
    r, code = _launch(tmp_path, "occlude@4-5")
    assert r["success"] is True and code == 0, r.get("reason")
    assert _counter(r, "sim", "frames_occluded_fault") >= 8  # 10 Hz camera for 1 s
    assert r["unsafe_commands"] == 0


@pytest.mark.timeout(300)
def test_failing_online_updates_keep_the_last_plan(tmp_path: Path) -> None:
    """Every online update fails: the controller goes on with the offline plan."""
    r, code = _launch(tmp_path, "update_fail@0")
    assert r["success"] is True and code == 0, r.get("reason")
    assert r["n_traj_updates"] == 0
    assert r["unsafe_commands"] == 0


@pytest.mark.timeout(300)
def test_stale_reordered_and_duplicated_updates_are_rejected(tmp_path: Path) -> None:
    """The planner also sends stale copies, swaps pairs and duplicates every update: the
    controller rejects the bad ones (counted by reason) and the grasp succeeds."""
    r, code = _launch(tmp_path, "update_stale@0", "update_reorder@0", "update_duplicate@0")
    assert r["success"] is True and code == 0, r.get("reason")
    ctl = r["service_counters"]["controller"]
    planner = r["service_counters"]["planner"]
    assert planner["fault_stale_copies"] > 0 and planner["fault_duplicates"] > 0
    assert planner["fault_reordered"] > 0
    # every bad copy is refused, by its reason
    assert ctl["rejected_stale"] >= planner["fault_stale_copies"]
    assert ctl["rejected_duplicate"] >= planner["fault_duplicates"]
    assert ctl["rejected_out_of_order"] > 0
    assert ctl["updates_accepted"] > 0 and ctl["rejected_jump"] == 0
    assert r["unsafe_commands"] == 0


def test_viewer_without_display_is_a_grpc_server(monkeypatch: pytest.MonkeyPatch) -> None:
    """``--viewer`` on a headless machine: a Rerun gRPC server the recorders can stream
    to (and a viewer can connect to later)."""
    import rerun as rr

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    proc, url = start_viewer(free_port())
    try:
        assert proc.poll() is None and url.startswith("rerun+http://127.0.0.1:")
        stream = rr.RecordingStream("dyngrasp-test", recording_id="viewer-test")
        stream.set_sinks(rr.GrpcSink(url))
        stream.log("probe", rr.Scalars([1.0]))
        stream.flush()
        assert proc.poll() is None
    finally:
        proc.terminate()
        proc.wait(10)
