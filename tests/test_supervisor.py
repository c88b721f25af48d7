"""The supervisor restarts a killed service and leaves no orphans."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from launcher.cpu import CpuMeter, cpu_seconds_from_stat
from launcher.supervisor import ServiceSpec, Supervisor
from tests.waiting import LOADED_S, wait_until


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
        wait_until(lambda: sup.restarts()["a"] > 0, LOADED_S, "the restart of a",
                   observe=sup.restarts)
        assert sup.restarts() == {"a": 1, "b": 0}
        assert sup.pid("a") != first
        assert all(sup.alive().values())
        pids = [sup.pid("a"), sup.pid("b")]
    finally:
        sup.stop(grace=2.0)
    wait_until(lambda: not any(_exists(p) for p in pids), LOADED_S, "both processes gone",
               observe=lambda: [p for p in pids if _exists(p)])
    assert any(what == "restarted" for _, name, what in sup.events if name == "a")


def test_cpu_seconds_from_a_stat_line_with_an_awkward_command_name() -> None:
    # fields 14-17 (utime, stime, cutime, cstime) = 250, 50, 7, 3 ticks at 100 ticks/s
    line = ("4242 (python -m a) b) R 1 4242 4242 0 -1 4194304 9000 0 0 0 "
            "250 50 7 3 20 0 5 0 123456 100000000 5000 18446744073709551615")
    assert cpu_seconds_from_stat(line, clock_ticks=100) == 3.1


def test_a_process_cpu_includes_its_live_children() -> None:
    """The sim's render worker is its child: its CPU time counts for the sim."""
    import subprocess
    import sys

    from launcher.cpu import _own_cpu_seconds, child_pids, process_cpu_seconds

    spin = subprocess.Popen([sys.executable, "-c",
                             "import time\nt = time.process_time()\n"
                             "while time.process_time() - t < 0.6: pass\ntime.sleep(30)"])
    try:
        wait_until(lambda: (_own_cpu_seconds(spin.pid) or 0.0) >= 0.5, 30.0,
                   "the child's CPU time", observe=lambda: _own_cpu_seconds(spin.pid))
        assert spin.pid in child_pids(os.getpid())
        mine, tree = _own_cpu_seconds(os.getpid()), process_cpu_seconds(os.getpid())
        assert tree - mine >= 0.5
    finally:
        spin.kill()
        spin.wait()


def test_cpu_meter_adds_up_incarnations() -> None:
    meter = CpuMeter()
    assert meter.seconds() is None  # nothing read yet: no figure, not zero
    pid = os.getpid()
    meter.sample("a", pid)
    first = meter.seconds()["a"]
    assert first > 0.0
    meter.restarted("a")
    meter._current["a"] = 0.5  # the new incarnation's sample
    assert meter.seconds()["a"] == first + 0.5


def _kill_until_restarted(sup: Supervisor, name: str) -> None:
    sup.kill(name, signal.SIGKILL)
    wait_until(lambda: sup.restarts()[name] > 0, 5.0, f"the restart of {name}",
               observe=sup.restarts)


def test_the_supervisor_measures_each_service_cpu(tmp_path: Path) -> None:
    """A spinning service accrues CPU time, a sleeping one almost none; the figures
    survive a restart (the killed incarnation's time is kept)."""
    table = [ServiceSpec("spin", "tests.fixtures.spinner"),
             ServiceSpec("idle", "tests.fixtures.sleeper")]
    sup = Supervisor(table, tmp_path, poll_period=0.02, backoff=0.05)
    sup.start()
    try:
        wait_until(lambda: (sup.cpu_seconds() or {}).get("spin", 0.0) >= 1.0, 30.0,
                   "the spinner's CPU time", observe=sup.cpu_seconds)
        before = sup.cpu_seconds()["spin"]
        _kill_until_restarted(sup, "spin")
        assert sup.cpu_seconds()["spin"] >= before - 1e-9
    finally:
        sup.stop(grace=2.0)
    cpu = sup.cpu_seconds()
    assert cpu["idle"] < 0.5 * cpu["spin"], cpu


def test_a_killed_service_keeps_its_cpu_up_to_the_kill(tmp_path: Path) -> None:
    """CPU is sampled only every ``cpu_period`` (here never after the first poll), so the
    kill itself must take the killed incarnation's figure: the spinner's time before the
    kill is not lost with it."""
    from launcher.cpu import _own_cpu_seconds

    table = [ServiceSpec("spin", "tests.fixtures.spinner")]
    sup = Supervisor(table, tmp_path, poll_period=0.02, backoff=0.05, cpu_period=3600.0)
    sup.start()
    try:
        pid = sup.pid("spin")
        wait_until(lambda: (_own_cpu_seconds(pid) or 0.0) >= 0.5, 30.0,
                   "the spinner's CPU time", observe=lambda: _own_cpu_seconds(pid))
        spent = _own_cpu_seconds(pid)
        _kill_until_restarted(sup, "spin")
        assert sup.cpu_seconds()["spin"] >= spent - 1e-9
    finally:
        sup.stop(grace=2.0)
