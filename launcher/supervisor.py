"""Start, watch and restart the services as plain OS processes.

The process table is data (``ServiceSpec``); ``Supervisor`` starts each entry as
``python -m <module> <args>`` in its own process group, restarts one that exits while
the run is on (counting restarts, with a short back-off), and on ``stop()`` terminates
every group (SIGTERM, then SIGKILL after a grace period), so that neither Ctrl-C nor a
failure leaves orphans. Output of each service goes to ``<log_dir>/<name>.log``. With a
``scheduling`` policy (``launcher.scheduling``) each service's priority and CPU set are
applied at its start and again at every poll (for the threads it starts later); the
outcome per service is in ``scheduling_outcome``, a refusal logged once.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from launcher.cpu import CpuMeter
from launcher.errors import SupervisorError
from launcher.scheduling import Applied, SchedulingPolicy, apply

__all__ = ["ServiceSpec", "Supervisor", "SupervisorError"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServiceSpec:
    """One row of the process table."""

    name: str
    module: str  # run as ``python -m module``
    args: tuple[str, ...] = ()
    restart: bool = True
    max_restarts: int = 5


@dataclass
class _Running:
    spec: ServiceSpec
    process: subprocess.Popen
    started: float
    restarts: int = 0
    given_up: bool = False


@dataclass
class Supervisor:
    """Runs a process table; see the module docstring."""

    table: list[ServiceSpec]
    log_dir: Path
    env: dict[str, str] = field(default_factory=dict)
    poll_period: float = 0.1  # [s]
    #: [s] between CPU samples: a sample reads every thread's /proc entry (~30 threads a
    #: service), so at every poll it cost the launcher ~3 s CPU an episode
    cpu_period: float = 1.0
    backoff: float = 0.3  # [s] before a restart
    scheduling: SchedulingPolicy | None = None

    def __post_init__(self) -> None:
        self._running: dict[str, _Running] = {}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.scheduling_outcome: dict[str, Applied] = {}
        self.events: list[tuple[float, str, str]] = []  # (wall time, service, what)
        self.cpu = CpuMeter()  # CPU seconds per service, sampled every poll

    def _spawn(self, spec: ServiceSpec) -> subprocess.Popen:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        out = open(self.log_dir / f"{spec.name}.log", "ab")  # noqa: SIM115 (child keeps it)
        env = {**os.environ, **self.env}
        cmd = [sys.executable, "-m", spec.module, *spec.args]
        try:
            proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                                    start_new_session=True)
        except OSError as exc:
            raise SupervisorError(f"cannot start {spec.name}: {exc}") from exc
        finally:
            out.close()
        self.scheduling_outcome.pop(spec.name, None)  # a new incarnation: try again
        self._schedule(spec.name, proc.pid)
        return proc

    def start(self) -> None:
        """Start every service and the watcher thread."""
        for spec in self.table:
            self._running[spec.name] = _Running(spec, self._spawn(spec), time.monotonic())
            self.events.append((time.time(), spec.name, "started"))
        self._thread = threading.Thread(target=self._watch, name="supervisor", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        cpu_due = 0.0  # [s monotonic] of the next CPU sample
        while not self._stop.wait(self.poll_period):
            now = time.monotonic()
            sample_cpu = now >= cpu_due
            if sample_cpu:
                cpu_due = now + self.cpu_period
            with self._lock:
                for name, run in self._running.items():
                    code = run.process.poll()
                    if code is None:
                        if sample_cpu:
                            self.cpu.sample(name, run.process.pid)
                        self._schedule(name, run.process.pid)
                    if code is None or run.given_up or self._stop.is_set():
                        continue
                    self.events.append((time.time(), name, f"exited {code}"))
                    log.warning("service %s exited with %s", name, code)
                    if not run.spec.restart or run.restarts >= run.spec.max_restarts:
                        run.given_up = True
                        log.error("service %s is not restarted again", name)
                        continue
                    self.cpu.restarted(name)
                    time.sleep(self.backoff)
                    run.process = self._spawn(run.spec)
                    run.restarts += 1
                    run.started = time.monotonic()
                    self.events.append((time.time(), name, "restarted"))

    def _schedule(self, name: str, pid: int) -> None:
        """Apply the policy to the service's threads (stops after a refusal)."""
        policy = self.scheduling
        if policy is None or not policy.wants(name):
            return
        last = self.scheduling_outcome.get(name)
        if last is not None and not last.ok:
            return
        outcome = apply(pid, name, policy)
        self.scheduling_outcome[name] = outcome
        if not outcome.ok:
            log.warning("scheduling not applied: %s", outcome.message)

    def scheduling_report(self) -> dict[str, dict]:
        """The policy's outcome per service, as result.json's ``scheduling``."""
        with self._lock:
            return {n: a.as_dict() for n, a in self.scheduling_outcome.items()}

    def pid(self, name: str) -> int:
        """PID of a running service."""
        with self._lock:
            return self._running[name].process.pid

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to a service's process group (fault injection)."""
        with self._lock:
            proc = self._running[name].process
            if proc.poll() is None:  # its CPU up to the kill (samples are cpu_period apart)
                self.cpu.sample(name, proc.pid)
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        self.events.append((time.time(), name, f"signal {sig}"))

    def restarts(self) -> dict[str, int]:
        """Restart count per service."""
        with self._lock:
            return {name: run.restarts for name, run in self._running.items()}

    def alive(self) -> dict[str, bool]:
        """Whether each service's process is running now."""
        with self._lock:
            return {name: run.process.poll() is None for name, run in self._running.items()}

    def cpu_seconds(self) -> dict[str, float] | None:
        """User + system CPU [s] per service over its incarnations (None off Linux)."""
        with self._lock:
            for name, run in self._running.items():
                if run.process.poll() is None:
                    self.cpu.sample(name, run.process.pid)
            return self.cpu.seconds()

    def stop(self, grace: float = 3.0) -> None:
        """Terminate every service (SIGTERM, then SIGKILL after ``grace`` s)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with self._lock:
            procs = [run.process for run in self._running.values()]
        for proc in procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace
        for proc in procs:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(2.0)
