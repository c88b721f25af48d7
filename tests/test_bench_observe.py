"""bench.observe on two poses: the issue's (6.1b) seed 3 (one far marker: a rough pose,
one view, then valid) and a pose seen from the start; the report's figures."""

from __future__ import annotations

import pytest

from bench.observe import Observation, parse_args, report


@pytest.fixture(scope="module")
def study(shared_offline_planner):
    return Observation(parse_args(["--camera-scale", "0.5"]), planner=shared_offline_planner)


def test_a_rough_pose_leads_to_a_view_and_a_valid_estimate(study) -> None:
    e = study.episode("b", 3)
    assert e["valid"] and len(e["moves"]) == 1
    [move] = e["moves"]
    assert move["source"] == "pose" and move["why"] == "a rough pose"
    assert move["statuses_before"]["rough"] > 0 and move["statuses_before"]["ok"] == 0
    # look window, plan lead, the move, settle: then the first frame is valid
    want = 2.0 + 3.0 + move["move_s"] + 0.5
    assert e["time_to_valid_s"] == pytest.approx(want, abs=0.11)
    assert e["error_mm"] < 5.0


def test_a_pose_in_view_needs_no_move_and_the_report_counts(study) -> None:
    e = study.episode("a", 0)
    assert e["valid"] and e["moves"] == [] and e["time_to_valid_s"] == 0.0
    out = report(study.args, [e, {"seed": 9, "valid": False, "moves": [{"move_s": 1.0}],
                                  "reason": "object not found after 1 observation views"}],
                 0.0, 1.0)
    assert out["valid"] == 1 and out["valid_rate"] == 0.5
    assert out["moves_histogram"] == [1, 1, 0, 0]
    assert out["failures"] == [{"seed": 9, "reason": "object not found after 1 observation "
                                                    "views"}]
    assert out["config"]["profile"] == "realism"
