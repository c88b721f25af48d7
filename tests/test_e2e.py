"""The whole stack end to end: `python launch.py` (make run's entry point) as a
subprocess, lockstep, reduced camera resolution, in the default world (the realism
profile of issue 13: every effect on), one grasp from each start state (6.1a), (6.1b)
and one of a moving object (issue 17), judged from the sim's truth, and the recording
checked for its content."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from services.planner.config import MOVING_T1_MIN_S

ROOT = Path(__file__).resolve().parents[1]
LOOP_SERVICES = ("vision", "estimator", "planner", "controller")


def _launch(tmp_path: Path, *args: str) -> dict:
    """``launch.py`` at half camera resolution with ``args``; the result it wrote."""
    result = tmp_path / "result.json"
    proc = subprocess.run(
        [sys.executable, "launch.py", "--camera-scale", "0.5", "--result", str(result), *args],
        cwd=ROOT, capture_output=True, text=True, timeout=540)
    assert result.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    r = json.loads(result.read_text())
    assert proc.returncode == 0, (r.get("reason"), proc.stderr[-2000:])
    assert r["realism"]["profile"] == "realism"  # the default world
    # the summary's first line says how it went, with every caveat
    assert proc.stdout.splitlines()[0].startswith("grasp SUCCEEDED"), proc.stdout[:400]
    return r


def _assert_nominal_grasp(r: dict, t1_min: float = 4.0) -> None:
    """Success from the truth, thesis timing (T1 from ``t1_min``: Table A.8's 4 s, or a
    moving target's), no restart, no unsafe event, few misses."""
    assert r["success"] is True
    assert r["lift_height_m"] >= 0.05
    assert r["held_between_fingers"] is True
    assert r["T2"] == pytest.approx(0.5)
    assert t1_min - 1e-6 <= r["T1"] <= 7.0 + 1e-6
    assert r["grasp_point_error_mm"] < 5.0
    assert r["n_traj_updates"] > 0 and r["n_kf_updates"] > 0
    # a miss (controller later than the 50 ms wall deadline: only under heavy load on
    # the shared 2 cores) holds the last torque for one step; allow a few per mille
    steps = r["service_counters"]["sim"]["steps"]
    assert r["deadline_misses"] <= 0.005 * steps
    assert r["unsafe_events"]["total"] == 0, r["unsafe_events"]["events"]
    assert all(n == 0 for n in r["restarts"].values())


#: entities a user looks at in the merged recording, with the fewest rows a whole grasp
#: (~12 s sim: camera at 10 Hz, joints at 50 Hz, estimates at 20 Hz) must leave in them
RECORDED = {
    "/world/camera/image": 80,  # the eye-in-hand images
    "/vision/image": 80,  # what vision saw, with the detected corners
    "/vision/image/corners": 50,
    "/tf/iiwa_joint_4": 400,  # the arm moving
    "/tf/sdh2_finger_1_distal": 400,  # the fingers closing
    "/world/object_truth": 400,
    "/world/object_estimate": 100,
    "/world/plan/offline/hand_path": 1,
    "/world/plan/grasp_point": 1,
    "/plots/sim/q": 400,
    "/plots/controller/tracking_error/j1": 400,
    "/plots/controller/torque/j1/tau": 400,
    "/plots/torque/tau_over_limit": 400,
    "/plots/estimator/innovation_mm": 50,
    "/plots/timeline/kalman_measurement": 50,
    "/plots/timeline/trajectory_update": 1,
    "/plots/plan/offline/q": 1,
    "/plots/image_bounds_margin_px": 50,
    "/plots/evaluation/estimate_error/translation_mm/norm": 50,
}


@pytest.mark.timeout(600)
def test_one_grasp_from_start_a_with_its_recording(tmp_path: Path) -> None:
    """(6.1a), seed 2: the grasp, and a merged recording that verifies and holds what a
    user opens it for (the robot, the images, the estimate against the truth, the plan,
    the tracking and the timeline), from one recording id."""
    from tests.rrd_contents import rrd_contents, rrd_rows

    rrd = tmp_path / "run.rrd"
    r = _launch(tmp_path, "--seed", "2", "--rrd", str(rrd))
    _assert_nominal_grasp(r)
    assert r["observation_moves"] == []
    assert r["rrd_verified"] is True and Path(r["rrd"]) == rrd
    rows = rrd_rows(rrd)
    short = {e: (rows.get(e, 0), n) for e, n in RECORDED.items() if rows.get(e, 0) < n}
    assert not short, f"entities with too few rows (got, want): {short}"
    # the URDF (its entity path holds an escaped slash: /world\/robot/...)
    assert any(e.replace("\\", "").startswith("/world/robot/") for e in rows)
    _, ids = rrd_contents(rrd)
    assert len(ids) == 1


@pytest.mark.timeout(600)
def test_one_grasp_from_start_b_after_the_observation_move(tmp_path: Path) -> None:
    """(6.1b), seed 3: from the start pose the fingers leave one marker in view, too far
    to trust (issue 14): vision's rough pose gives the planner a view of all three, the
    run moves there first (said on the summary's first line), then grasps."""
    r = _launch(tmp_path, "--seed", "3", "--q0", "b", "--no-rrd")
    _assert_nominal_grasp(r)
    assert r["q0"] == "b"
    [move] = r["observation_moves"]
    assert move["source"] == "pose" and move["reason"].endswith("a rough pose")
    assert move["markers_expected"] == [1, 2, 3]


@pytest.mark.timeout(600)
def test_one_grasp_of_an_object_riding_a_conveyor(tmp_path: Path) -> None:
    """Issue 17: the support carries the object at 3 cm/s (heading drawn from seed 1);
    the estimator tracks its velocity from the camera, the planner aims at the pose it
    predicts at the grasp time, and the hand grasps it in motion, before the path ends;
    the recording shows the predicted path."""
    from tests.rrd_contents import rrd_rows

    rrd = tmp_path / "run.rrd"
    r = _launch(tmp_path, "--seed", "1", "--motion", "linear:0.03", "--rrd", str(rrd))
    _assert_nominal_grasp(r, t1_min=MOVING_T1_MIN_S)
    assert r["T1"] < 4.0  # the moving planner's shorter approach
    m = r["motion"]
    assert m["kind"] == "linear" and m["speed_mps"] == 0.03
    assert m["path_ended_before_grasp"] is False and m["time_to_grasp_s"] < m["path_end_s"]
    assert m["prediction_error_1s_mm"]["n"] > 50
    assert m["prediction_error_1s_mm"]["median"] < 10.0
    assert m["estimate_error_at_plan_mm"] < 10.0
    counters = r["service_counters"]["planner"]
    assert counters["moving_plans"] >= 1
    # every update absorbed the moving target (a late one may find the grasp started)
    assert not any(v for k, v in counters.items()
                   if k.startswith("updates_failed") and k != "updates_failed_horizon")
    assert rrd_rows(rrd).get("/world/object/predicted_path", 0) >= 50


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
    """Ground truth stays out of the loop: no loop service refers to topics.TRUTH, the
    GroundTruth message or the safety monitor's events (topics.UNSAFE, UnsafeEvent)."""
    for path in (ROOT / "services" / service).glob("*.py"):
        names = _names(ast.parse(path.read_text()))
        for truth_only in ("TRUTH", "GroundTruth", "UNSAFE", "UnsafeEvent"):
            assert truth_only not in names, path
