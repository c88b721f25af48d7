"""Priorities and CPU sets of the services (issue 15, item 3): applied to every thread,
re-applied for threads started later, and a refusal reported, never fatal."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from launcher import scheduling
from launcher.scheduling import (
    SchedulingError,
    SchedulingPolicy,
    apply,
    parse_pins,
    realtime_policy,
    thread_ids,
)
from launcher.summary import caveats
from launcher.supervisor import ServiceSpec, Supervisor
from tests.waiting import LOADED_S, wait_until

ROOT = Path(__file__).resolve().parents[1]
#: this machine lets the test raise a priority (root or CAP_SYS_NICE)
try:
    os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0))
    _probe = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(5)"])
    try:
        os.setpriority(os.PRIO_PROCESS, _probe.pid, -1)
        CAN_RAISE = True
    except PermissionError:
        CAN_RAISE = False
    finally:
        _probe.kill()
        _probe.wait()
except OSError:
    CAN_RAISE = False


def test_pins_are_parsed_and_bad_ones_named() -> None:
    assert parse_pins("sim=1,controller=1+0") == {"sim": (1,), "controller": (0, 1)}
    assert parse_pins(None) == {} and parse_pins("") == {}
    for bad in ("sim", "sim=", "=1", "sim=a", "sim=-1"):
        with pytest.raises(SchedulingError, match="--pin takes"):
            parse_pins(bad)
    with pytest.raises(SchedulingError, match="no service 'simm'"):
        parse_pins("simm=1")
    policy = realtime_policy({"vision": (0,)})
    assert policy.nice == {"sim": -10, "controller": -10, "planner": -10}
    assert policy.cpus == {"vision": (0,)}
    assert realtime_policy(raise_priority=False).nice == {}


def _threads_child(n: int) -> subprocess.Popen:
    code = ("import threading, time\n"
            f"for _ in range({n}): threading.Thread(target=time.sleep, args=(60,),"
            " daemon=True).start()\nprint('up', flush=True)\ntime.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "up"
    return proc


def test_every_thread_gets_the_priority_and_the_cpu_set() -> None:
    """Niceness 5 (a lower priority, which needs no privilege, so the test runs for any
    user; the loop's -10 takes the same path) and CPU 0 on all threads."""
    proc = _threads_child(3)
    try:
        tids = thread_ids(proc.pid)
        assert len(tids) >= 4
        out = apply(proc.pid, "sim", SchedulingPolicy(nice={"sim": 5}, cpus={"sim": (0,)}))
        assert out.ok and out.message == ""
        assert out.nice_observed == 5 and out.cpus_observed == (0,)
        assert [os.getpriority(os.PRIO_PROCESS, t) for t in tids] == [5] * len(tids)
        assert all(os.sched_getaffinity(t) == {0} for t in tids)
        # a service the policy does not name is left as it is
        untouched = apply(proc.pid, "vision", SchedulingPolicy(nice={"sim": 8}))
        assert untouched.ok and untouched.nice_observed == 5
    finally:
        proc.kill()
        proc.wait()


def test_a_refusal_is_reported_and_the_service_runs_on(monkeypatch) -> None:
    proc = _threads_child(1)
    try:
        def refuse(*_args) -> None:
            raise PermissionError(1, "Operation not permitted")

        monkeypatch.setattr(scheduling.os, "setpriority", refuse)
        out = apply(proc.pid, "sim", SchedulingPolicy(nice={"sim": -10}))
        assert not out.ok and "root or CAP_SYS_NICE" in out.message
        assert out.message.startswith("sim: niceness -10 refused")
        monkeypatch.undo()
        bad_cpu = apply(proc.pid, "controller", SchedulingPolicy(cpus={"controller": (4096,)}))
        assert not bad_cpu.ok and "CPUs [4096]" in bad_cpu.message
        assert proc.poll() is None  # still running
        r = {"scheduling": {"sim": out.as_dict(), "controller": bad_cpu.as_dict()}}
        first = caveats(r)
        assert any(c.startswith("scheduling not applied (sim: niceness -10 refused")
                   for c in first)
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.skipif(not CAN_RAISE, reason="bringing a thread back from niceness 0 to -3 "
                    "raises its priority: needs root or CAP_SYS_NICE (CI runs as root)")
def test_the_supervisor_reapplies_to_threads_started_later(tmp_path: Path) -> None:
    """A thread at normal priority (the fixture's late thread puts itself there) is
    brought to the policy's niceness at the next poll."""
    sup = Supervisor([ServiceSpec("sim", "tests.fixtures.late_threads")], tmp_path,
                     env={"PYTHONPATH": str(ROOT)}, poll_period=0.05,
                     scheduling=SchedulingPolicy(nice={"sim": -3}))
    sup.start()
    try:
        pid = sup.pid("sim")
        wait_until(lambda: len(thread_ids(pid)) >= 2, LOADED_S, "the late thread",
                   observe=lambda: thread_ids(pid))
        wait_until(lambda: all(os.getpriority(os.PRIO_PROCESS, t) == -3
                               for t in thread_ids(pid)), 10.0, "every thread at -3",
                   observe=lambda: [os.getpriority(os.PRIO_PROCESS, t)
                                    for t in thread_ids(pid)])
        assert sup.scheduling_outcome["sim"].ok
    finally:
        sup.stop()


def test_the_launcher_policy_follows_the_mode_and_the_options() -> None:
    from argparse import Namespace

    from launcher.run import scheduling_policy

    assert scheduling_policy(Namespace(mode="lockstep", pin=None, priority="auto")) is None
    lock = scheduling_policy(Namespace(mode="lockstep", pin="sim=0", priority="auto"))
    assert lock.nice == {} and lock.cpus == {"sim": (0,)}
    rt = scheduling_policy(Namespace(mode="realtime", pin=None, priority="auto"))
    assert rt.nice == {"sim": -10, "controller": -10, "planner": -10}
    off = scheduling_policy(Namespace(mode="realtime", pin=None, priority="off"))
    assert off.nice == {} and not off.wants("sim")


def test_the_niceness_also_goes_to_the_sessions_autogroup() -> None:
    """With session autogroups the per-thread niceness weighs only inside the session;
    apply() writes it to the autogroup of a service that leads its own session."""
    if not scheduling.autogroups_enabled():  # the fallback has its own test below
        pytest.skip("this kernel does not schedule by session autogroup: nothing to write")
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                            start_new_session=True)
    try:
        assert scheduling.autogroup_nice(proc.pid) == 0
        out = apply(proc.pid, "sim", SchedulingPolicy(nice={"sim": 5}))  # lowering: no root
        assert out.ok, out.message
        assert out.autogroup_nice_observed == 5 == scheduling.autogroup_nice(proc.pid)
        assert out.as_dict()["autogroup_nice_observed"] == 5
        if os.geteuid() == 0:  # raising needs root
            out = apply(proc.pid, "sim", SchedulingPolicy(nice={"sim": -10}))
            assert out.ok and out.autogroup_nice_observed == -10
    finally:
        proc.kill()
        proc.wait()
    assert scheduling.autogroup_nice(10**9) is None  # no such process


def test_without_autogroups_nothing_is_written(monkeypatch) -> None:
    """Where the kernel does not schedule by autogroup, apply() leaves the session's
    autogroup as it is and reports ok (the per-thread niceness still applies)."""
    monkeypatch.setattr(scheduling, "autogroups_enabled", lambda: False)
    written: list = []
    monkeypatch.setattr(scheduling.Path, "write_text",
                        lambda self, text: written.append((self, text)))
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                            start_new_session=True)
    try:
        out = apply(proc.pid, "sim", SchedulingPolicy(nice={"sim": 5}))
        assert out.ok, out.message
        assert written == []
        assert out.nice_observed == 5  # the threads' niceness still set
    finally:
        proc.kill()
        proc.wait()
