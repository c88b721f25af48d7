"""bench.offline_planning --workers (issue 16, item 3): a pool of real planner services
over Zenoh answers the study's poses; a run resumes from its rows file; a pose planned by
a worker gives the row the in-process study gives."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bench.offline_planning import main
from models.params import SCENARIO
from services.planner.planner import OfflinePlanner
from services.planner.study import plan_pose


def test_a_pool_resumes_and_plans_as_the_process_does(tmp_path: Path,
                                                      offline_planner: OfflinePlanner) -> None:
    report = tmp_path / "study.json"
    assert main(["--n", "1", "--seed", "5", "--no-printed", "--json", str(report)]) == 0
    first = json.loads(report.read_text())
    assert first["workers"] == 0 and first["poses_this_run"] == 1
    assert main(["--n", "2", "--seed", "5", "--no-printed", "--workers", "1",
                 "--json", str(report)]) == 0
    pooled = json.loads(report.read_text())
    assert pooled["workers"] == 1 and pooled["poses_this_run"] == 1  # seed 5 was there
    assert pooled["complete"] and pooled["seeds_failed"] == []
    assert pooled["throughput_poses_per_s"] > 0
    assert [r["seed"] for r in pooled["rows"]] == [5, 6]
    lines = (tmp_path / "study.rows.jsonl").read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[0])["study"]["printed"] is False
    here = plan_pose(6, np.asarray(SCENARIO.q0_a), offline_planner, None)
    there = pooled["rows"][1]
    for key in ("solved", "verified", "cause", "T1", "T3", "phi_g_deg", "iterations"):
        assert there[key] == here[key], key
