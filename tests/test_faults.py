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


def test_parse_fault() -> None:
    f = launch.parse_fault("kill:vision@4.0")
    assert (f.kind, f.target, f.t_sim) == ("kill", "vision", 4.0)
    for bad in ("kill:vision", "kill:nobody@1", "boom:vision@1", "kill:vision@-1",
                "kill:vision@x"):
        with pytest.raises(argparse.ArgumentTypeError):
            launch.parse_fault(bad)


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
