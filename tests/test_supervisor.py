"""The supervisor restarts a killed service and leaves no orphans."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from launcher.supervisor import ServiceSpec, Supervisor
from tests.waiting import wait_until


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_restart_after_kill_and_clean_stop(tmp_path: Path) -> None:
    table = [ServiceSpec("a", "tests.fixtures.sleeper"), ServiceSpec("b", "tests.fixtures.sleeper")]
    sup = Supervisor(table, tmp_path, poll_period=0.02, backoff=0.05)
    sup.start()
    try:
        first = sup.pid("a")
        sup.kill("a", signal.SIGKILL)
        wait_until(lambda: sup.restarts()["a"] > 0, 5.0, "the restart of a",
                   observe=sup.restarts)
        assert sup.restarts() == {"a": 1, "b": 0}
        assert sup.pid("a") != first
        assert all(sup.alive().values())
        pids = [sup.pid("a"), sup.pid("b")]
    finally:
        sup.stop(grace=2.0)
    wait_until(lambda: not any(_exists(p) for p in pids), 5.0, "both processes gone",
               observe=lambda: [p for p in pids if _exists(p)])
    assert any(what == "restarted" for _, name, what in sup.events if name == "a")
