"""The one-screen summary of ``make run`` (launcher.summary)."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from launcher.summary import summary  # noqa: E402


def test_summary_of_a_success_names_the_figures() -> None:
    r = {"success": True, "q0": "a", "seed": 2, "mode": "lockstep", "camera_scale": 1.0,
         "lift_height_m": 0.475, "held_between_fingers": True, "T1": 4.0, "T2": 0.5,
         "T3": 4.0, "offline_plan_wall_s": 0.93, "grasp_point_error_mm": 0.09,
         "estimate_error_at_grasp": {"translation_mm": 0.19, "rotation_deg": 0.14},
         "n_kf_updates": 144, "n_traj_updates": 27,
         "online_update_wall_ms": {"median": 2.0, "p95": 6.5}, "deadline_misses": 0,
         "unsafe_commands": 0, "restarts": {"sim": 0, "vision": 1}, "faults_injected": [
             {"fault": "kill:vision@4"}], "wall_s": 49.5, "rrd": "/x/run.rrd",
         "rrd_verified": True}
    text = summary(r, Path("/x/result.json"))
    # a success that needed a restart after an injected fault says so on its first line
    assert text.splitlines()[0] == "grasp SUCCEEDED (with 1 restarts, 1 injected faults)"
    for part in ("lifted 0.475 m", "4.00 / 0.50 / 4.00 s", "|G - g| at finger closing 0.09 mm",
                 "144 Kalman updates, 27 trajectory updates", "{'vision': 1}",
                 "kill:vision@4", "result: /x/result.json", "recording: /x/run.rrd"):
        assert part in text, part
    assert len(text.splitlines()) <= 12  # one screen


def test_summary_of_an_early_failure_has_no_holes() -> None:
    text = summary({"success": False, "reason": "timed out waiting for heartbeats"},
                          Path("r.json"))
    assert text.startswith("grasp FAILED: timed out waiting for heartbeats")
    assert "lifted - m" not in text and "lifted -" in text
    assert "None" not in text


def test_first_line_names_every_kind_of_trouble_of_a_success() -> None:
    """Deadline misses, saturation, failed and rejected updates, an observation move:
    each makes the first line, none of them hides behind SUCCEEDED."""
    r = {"success": True, "deadline_misses": 4, "unsafe_commands": 0, "observation_move": True,
         "service_counters": {"controller": {"torque_saturated": 3, "updates_rejected": 2},
                              "planner": {"updates_failed_ik": 1, "updates_failed_qp": 5}}}
    first = summary(r, Path("r.json")).splitlines()[0]
    assert first == ("grasp SUCCEEDED (with 4 deadline misses, 3 saturated torques, "
                     "6 failed online updates, 2 rejected online updates, "
                     "observation move first)")
    clean = summary({"success": True, "deadline_misses": 0}, Path("r.json"))
    assert clean.splitlines()[0] == "grasp SUCCEEDED"
