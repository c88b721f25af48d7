"""The fault matrix end to end (``launch.py --inject FAULT@T``, grammar in common/faults.py).

Four episodes, each one grasp at half camera resolution, combine faults whose counters
keep them apart: kill -9 or SIGTERM of every service mid-approach, dropped frames, false
detections, an occlusion, failing, stale, reordered and duplicated online updates. Every
episode but the sim's kill must end with a successful grasp (the controller's resume of
the plan under way included), with the unsafe events of the sim's safety monitor it is
allowed, and with no process left over."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from launcher.cli import parse_inject  # noqa: E402
from launcher.processes import SERVICES, free_port, process_table  # noqa: E402
from launcher.viewer import start_viewer, stop_viewer  # noqa: E402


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
    """One grasp at half camera resolution with the faults injected; (result, exit code).

    In the ideal world (``--ideal``): the counters these tests assert (frames dropped,
    measurements gated, updates refused) must come from the injected faults alone, not
    from the realism profile's noise; the e2e test covers the default (realism) world."""
    result = tmp_path / "result.json"
    proc = subprocess.run(
        [sys.executable, "launch.py", "--seed", str(seed), "--camera-scale", "0.5",
         "--no-rrd", "--ideal", "--result", str(result), "--inject", *inject],
        cwd=ROOT, capture_output=True, text=True, timeout=280)
    assert result.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(result.read_text()), proc.returncode


def _restarts(**counts: int) -> dict:
    return {s: counts.get(s, 0) for s in SERVICES}


def _counter(r: dict, service: str, name: str) -> int:
    return int(r["service_counters"].get(service, {}).get(name, 0))


def _injected(r: dict) -> dict[str, float]:
    """The faults carried out by launch and the sim time each one happened at [s]."""
    return {f["fault"]: f["t_sim"] for f in r["faults_injected"] if "t_sim" in f}


def _assert_grasped(r: dict, code: int) -> None:
    assert r["success"] is True and code == 0, r.get("reason")
    assert r["held_between_fingers"] is True and r["lift_height_m"] >= 0.05
    assert r["alive_after_stop"] == []
    assert r["faults_pending"] == []


def _assert_safe(r: dict) -> None:
    """No unsafe event in the episode (the sim's safety monitor, services/sim/safety.py)."""
    ev = r["unsafe_events"]
    assert ev["total"] == 0, ev["events"]


@pytest.mark.timeout(300)
def test_vision_killed_estimator_terminated_and_updates_stale_reordered_duplicated(
        tmp_path: Path) -> None:
    """kill -9 of vision at 4 s and SIGTERM of the estimator at 5 s (both early in T1)
    while the planner also sends stale copies, swaps pairs and duplicates every online
    update: each service is restarted once, the estimate and the plan keep their last
    values meanwhile, the controller refuses every bad copy (counted by reason, apart
    from the restarts) and the grasp succeeds with no unsafe event."""
    r, code = _launch(tmp_path, "kill:vision@4.0", "term:estimator@5.0", "update_stale@0",
                      "update_reorder@0", "update_duplicate@0")
    injected = _injected(r)
    assert set(injected) == {"kill:vision@4", "term:estimator@5"}
    assert 4.0 <= injected["kill:vision@4"] < 4.5 and 5.0 <= injected["term:estimator@5"] < 5.5
    assert r["restarts"] == _restarts(vision=1, estimator=1)
    _assert_grasped(r, code)
    _assert_safe(r)
    ctl, planner = r["service_counters"]["controller"], r["service_counters"]["planner"]
    assert planner["fault_stale_copies"] > 0 and planner["fault_duplicates"] > 0
    assert planner["fault_reordered"] > 0
    assert ctl["rejected_stale"] >= planner["fault_stale_copies"]
    assert ctl["rejected_duplicate"] >= planner["fault_duplicates"]
    assert ctl["rejected_out_of_order"] > 0
    assert ctl["updates_accepted"] > 0 and ctl["rejected_jump"] == 0


@pytest.mark.timeout(300)
def test_controller_killed_with_frames_dropped_and_every_update_failing(
        tmp_path: Path) -> None:
    """kill -9 of the controller at 4 s while half of the frames are dropped and every
    online update fails: the sim holds the last torque (lockstep misses, or its watchdog
    on a slow restart) until the restarted controller resumes the offline plan under
    way, and the grasp succeeds. The only unsafe events allowed are torque steps when a
    hold begins and when the controller takes over again (a real drive sees them too);
    nothing else (measured: none)."""
    r, code = _launch(tmp_path, "kill:controller@4.0", "drop:0.5@0", "update_fail@0")
    t_kill = _injected(r)["kill:controller@4"]
    assert r["restarts"] == _restarts(controller=1)
    _assert_grasped(r, code)
    assert _counter(r, "controller", "plans_resumed") == 1
    # lockstep: while no controller answers, each step waits its 50 ms deadline and
    # holds the last torque (a miss); the sim's watchdog holds only after 50 ms of sim
    # time without a command, which a quick restart does not reach
    assert _counter(r, "sim", "deadline_misses") >= 1
    assert _counter(r, "sim", "frames_dropped_fault") > 20
    assert r["n_traj_updates"] == 0 and _counter(r, "planner", "updates_failed_fault") > 0
    ev = r["unsafe_events"]
    assert set(k for k, n in ev["counts"].items() if n) <= {"torque_rate"}, ev["events"]
    assert all(t_kill <= e["t_sim"] <= t_kill + 30.0 for e in ev["events"]), ev["events"]


@pytest.mark.timeout(300)
def test_planner_killed_with_false_detections_and_an_occlusion(tmp_path: Path) -> None:
    """kill -9 of the planner at 4 s while half of the detections are replaced by false
    ones 5-50 cm away and the object is hidden for 1 s: the planner is restarted, the
    controller goes on with the plan it has, the estimator gates the false detections
    and keeps its estimate through the occlusion; the grasp succeeds safely."""
    r, code = _launch(tmp_path, "kill:planner@4.0", "false:0.5@0", "occlude@5-6")
    assert list(_injected(r)) == ["kill:planner@4"]
    assert r["restarts"] == _restarts(planner=1)
    _assert_grasped(r, code)
    _assert_safe(r)
    injected = _counter(r, "vision", "false_detections_injected")
    assert injected > 5
    assert _counter(r, "estimator", "measurements_gated") >= injected * 0.9
    assert _counter(r, "sim", "frames_occluded_fault") >= 8  # 10 Hz camera for 1 s
    assert r["estimate_error_at_grasp"]["translation_mm"] < 5.0


@pytest.mark.timeout(300)
def test_sim_killed_ends_the_episode_as_lost(tmp_path: Path) -> None:
    """kill -9 of the sim: the physics state is gone; the run ends with that reason,
    the restart is counted, nothing is left running."""
    r, code = _launch(tmp_path, "kill:sim@4.0")
    assert r["success"] is False and code == 1
    assert "physics state is lost" in r["reason"]
    assert r["restarts"] == _restarts(sim=1)
    assert r["alive_after_stop"] == []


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
        stop_viewer(proc)
    # the viewer binary (a child of the `rerun` wrapper, in its session) ended with it
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)
