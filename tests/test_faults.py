"""Fault injection end to end: SIGKILL of a service's process group mid-approach, the
supervisor restarts it and the grasp goes on (``launch.py --inject kill:<service>@T``)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import launch  # noqa: E402


def test_parse_inject() -> None:
    f = launch.parse_inject("kill:vision@4.0")
    assert (f.kind, f.target, f.t0, f.service) == ("kill", "vision", 4.0, "launch")
    for bad in ("kill:vision", "kill:nobody@1", "boom:vision@1", "kill:vision@-1",
                "kill:vision@x", "drop:1.5@1-2", "occlude:3@1-2", "drop@3-2"):
        with pytest.raises(argparse.ArgumentTypeError):
            launch.parse_inject(bad)


def test_service_faults_are_handed_to_the_service_that_carries_them_out() -> None:
    args = argparse.Namespace(mode="lockstep", camera_scale=0.5, camera_rate=10.0,
                              rrd_dir=None, inject=[launch.parse_inject(s) for s in (
                                  "kill:vision@4", "drop:0.5@3-6", "false@2-3",
                                  "update_duplicate@0")])
    table = {s.name: s.args for s in launch.process_table("r", 7447, args)}
    assert table["sim"][-2:] == ("--fault", "drop:0.5@3-6")
    assert table["vision"][-2:] == ("--fault", "false:0.5@2-3")
    assert table["planner"][-2:] == ("--fault", "update_duplicate@0")
    assert "--fault" not in table["controller"] and "--fault" not in table["estimator"]


@pytest.mark.timeout(240)
def test_vision_killed_mid_approach_is_restarted_and_grasp_succeeds(tmp_path: Path) -> None:
    """kill -9 of vision at sim 4.0 s (the plan starts ~3 s after the estimate is valid,
    so this is early in T1): restarted once, no unsafe command, the run completes; the
    estimate keeps its last value meanwhile and the plan suffices, so the grasp succeeds."""
    result = tmp_path / "result.json"
    proc = subprocess.run(
        [sys.executable, "launch.py", "--seed", "0", "--camera-scale", "0.5", "--no-rrd",
         "--result", str(result), "--inject", "kill:vision@4.0"],
        cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert result.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    r = json.loads(result.read_text())
    assert [f["fault"] for f in r["faults_injected"]] == ["kill:vision@4"]
    fault = r["faults_injected"][0]
    assert fault["t_sim"] >= 4.0 and fault["t_sim"] < 4.5
    assert "wall_time" in fault
    assert r["restarts"] == {"sim": 0, "vision": 1, "estimator": 0, "planner": 0,
                             "controller": 0}
    assert r["unsafe_commands"] == 0
    assert r["alive_after_stop"] == []
    assert r["success"] is True, r.get("reason")
    assert proc.returncode == 0


def test_viewer_without_display_is_a_grpc_server(monkeypatch: pytest.MonkeyPatch) -> None:
    """``--viewer`` on a headless machine: a Rerun gRPC server the recorders can stream
    to (and a viewer can connect to later)."""
    import rerun as rr

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    proc, url = launch.start_viewer(launch._free_port())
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
