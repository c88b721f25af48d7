"""bench.offline_planning --workers / --remote-workers (issue 16, item 3): a pool of
real planner services over Zenoh (one started by the pool, one by hand as on another
host) answers the study's poses; a run resumes from its rows file; a pose planned by a
worker gives the row the in-process study gives."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench.offline_planning import main
from launcher.processes import free_port
from models.params import SCENARIO
from services.planner.planner import OfflinePlanner
from services.planner.study import plan_pose

ROOT = Path(__file__).resolve().parents[1]


def _remote_worker(port: int, run_id: str) -> subprocess.Popen:
    """A planner as another host would start it, once the pool listens on ``port``."""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.2)
    return subprocess.Popen([sys.executable, "-m", "services.planner", "--run-id", run_id,
                             "--connect", f"tcp/127.0.0.1:{port}",
                             "--listen", "tcp/127.0.0.1:0"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_a_pool_resumes_and_plans_as_the_process_does(tmp_path: Path,
                                                      offline_planner: OfflinePlanner) -> None:
    """One pose in this process, then three more (one of them already there) by a pool
    of a local worker and a "remote" one (started by hand, as on another host)."""
    report = tmp_path / "study.json"
    assert main(["--n", "1", "--seed", "5", "--no-printed", "--json", str(report)]) == 0
    first = json.loads(report.read_text())
    assert first["workers"] == 0 and first["poses_this_run"] == 1
    port = free_port()
    remote: list[subprocess.Popen] = []
    starter = threading.Thread(target=lambda: remote.append(_remote_worker(port, "tp-r0")))
    starter.start()
    try:
        assert main(["--n", "4", "--seed", "5", "--no-printed", "--workers", "1", "--resume",
                     "--remote-workers", "1", "--listen", f"tcp/127.0.0.1:{port}",
                     "--pool-id", "tp", "--json", str(report)]) == 0
    finally:
        starter.join()
        for p in remote:
            p.terminate()
            p.wait(20)
    pooled = json.loads(report.read_text())
    assert pooled["workers"] == 1 and pooled["remote_workers"] == 1
    assert pooled["poses_this_run"] == 3  # seed 5 was there
    assert pooled["complete"] and pooled["seeds_failed"] == []
    assert pooled["throughput_poses_per_s"] > 0
    assert [r["seed"] for r in pooled["rows"]] == [5, 6, 7, 8]
    assert {r["worker"] for r in pooled["rows"][1:]} == {"tp-w0", "tp-r0"}  # both answered
    lines = (tmp_path / "study.rows.jsonl").read_text().splitlines()
    assert len(lines) == 5 and json.loads(lines[0])["study"]["printed"] is False
    here = plan_pose(6, np.asarray(SCENARIO.q0_a), offline_planner, None)
    there = pooled["rows"][1]
    for key in ("solved", "verified", "cause", "T1", "T3", "phi_g_deg", "iterations"):
        assert there[key] == here[key], key
