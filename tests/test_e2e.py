"""The whole stack end to end: `python launch.py` (make run's entry point) as a
subprocess, lockstep, reduced camera resolution, one grasp judged from the sim's truth."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOOP_SERVICES = ("vision", "estimator", "planner", "controller")


@pytest.mark.timeout(600)
def test_one_grasp_succeeds(tmp_path: Path) -> None:
    result = tmp_path / "result.json"
    proc = subprocess.run(
        [sys.executable, "launch.py", "--seed", "2", "--camera-scale", "0.5",
         "--result", str(result)],
        cwd=ROOT, capture_output=True, text=True, timeout=540)
    assert result.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    r = json.loads(result.read_text())
    assert proc.returncode == 0, (r.get("reason"), proc.stderr[-2000:])
    assert r["success"] is True
    assert r["lift_height_m"] >= 0.05
    assert r["held_between_fingers"] is True
    assert r["T2"] == pytest.approx(0.5)
    assert 4.0 - 1e-6 <= r["T1"] <= 7.0 + 1e-6
    # a miss (controller later than the 50 ms wall deadline: only under heavy load on
    # the shared 2 cores) holds the last torque for one step; allow a few per mille
    steps = r["service_counters"]["sim"]["steps"]
    assert r["deadline_misses"] <= 0.005 * steps
    assert r["unsafe_commands"] == 0
    assert all(n == 0 for n in r["restarts"].values())


def test_launch_help_runs() -> None:
    """The entry point starts and parses its arguments."""
    proc = subprocess.run([sys.executable, "launch.py", "--help"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "--seed" in proc.stdout


def _names(tree: ast.AST) -> set[str]:
    return {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)} | \
        {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}


@pytest.mark.parametrize("service", LOOP_SERVICES)
def test_no_loop_service_uses_the_truth_topic(service: str) -> None:
    """Ground truth stays out of the loop: no loop service refers to topics.TRUTH or
    the GroundTruth message."""
    for path in (ROOT / "services" / service).glob("*.py"):
        names = _names(ast.parse(path.read_text()))
        assert "TRUTH" not in names, path
        assert "GroundTruth" not in names, path
