"""A pool of planner services for the offline Monte-Carlo study (issue 16, item 3).

:class:`PlannerPool` starts N planner processes (``python -m services.planner``, the
same service launch.py runs), each in its own namespace ``<run>-w<i>`` connected to the
pool's Zenoh session, waits for their first heartbeat (a planner beats only once its
solvers exist), and hands out poses: one thread per worker takes the next seed, asks
its planner (``planner/study_request``, ``services.planner.study``) and passes the row
on. A worker that fails a pose (no reply in time) gives the seed back and stops; the
pool goes on with the others.

Workers on other hosts (``remote``): the pool's first session listens on ``listen``
(a routable endpoint, e.g. ``tcp/10.0.0.2:7447``) and waits for ``remote`` planners
started there by hand, in the namespaces ``<pool_id>-r<j>``::

    python -m services.planner --run-id <pool_id>-r0 --connect tcp/10.0.0.2:7447 \
        --listen tcp/10.0.0.1:0 --allow-remote

(the unsecured peer mesh of docs/deployment.md: each host listens on its routable
address, so that gossip connects the peers directly).

:class:`RowsFile` keeps the rows, one JSON line per pose after a first line with the
study's configuration, so that an interrupted run resumes where it stopped (the seeds
already in the file are not asked again; a file of another configuration is refused).
"""

from __future__ import annotations

import json
import logging
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from common.bus import Bus, BusConfig
from common.errors import QueryError
from launcher.processes import free_port
from schemas import topics
from schemas.planning import StudyRequest
from schemas.system import Status

__all__ = ["PlannerPool", "PoolError", "RowsFile"]

log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[1]


#: [s wall] the warm-up's bound (``PlannerPool.warm_up_timeout``)
WARM_UP_TIMEOUT_S = 1800.0


class PoolError(Exception):
    """The pool cannot run: no worker came up, or a rows file of another study."""


class RowsFile:
    """The rows of one study on disk: a header line ``{"study": config}``, then one JSON
    object per pose (``seed`` first), appended as they come."""

    def __init__(self, path: Path, config: dict) -> None:
        self.path = Path(path)
        self.rows: dict[int, dict] = {}
        self._lock = threading.Lock()
        if self.path.exists() and self.path.stat().st_size > 0:
            lines = self.path.read_text().splitlines()
            head = json.loads(lines[0])
            if head.get("study") != config:
                raise PoolError(f"{self.path} holds another study: {head.get('study')} "
                                f"(this one: {config}); give another --rows file")
            for line in lines[1:]:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:  # a line cut by an interruption
                    continue
                self.rows[int(row["seed"])] = row
            if not self.path.read_bytes().endswith(b"\n"):
                with self.path.open("a") as f:
                    f.write("\n")  # the next row starts on a line of its own
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json.dumps({"study": config}) + "\n")

    def add(self, row: dict) -> None:
        """Append one pose's row (thread-safe)."""
        with self._lock:
            self.rows[int(row["seed"])] = row
            with self.path.open("a") as f:
                f.write(json.dumps(row) + "\n")

    def missing(self, seeds: range) -> list[int]:
        """The seeds of ``seeds`` without a row yet, in order."""
        return [s for s in seeds if s not in self.rows]


class PlannerPool:
    """N planner services answering study requests (module docstring)."""

    def __init__(self, workers: int, run_id: str = "study", startup_timeout: float = 300.0,
                 pose_timeout: float = 300.0, remote: int = 0,
                 listen: str | None = None) -> None:
        if workers < 0 or remote < 0 or workers + remote < 1:
            raise PoolError("a pool needs at least one worker")
        if remote and listen is None:
            raise PoolError("remote workers need the endpoint they connect to (listen)")
        self.run_ids = ([f"{run_id}-w{i}" for i in range(workers)]
                        + [f"{run_id}-r{j}" for j in range(remote)])
        self.pose_timeout = pose_timeout
        #: [s wall] for a worker to build a study's planners (several per worker: the
        #: variant's and the printed one, each a few CasADi builds; measured: more than
        #: 300 s for two workers at nice 19 beside two benchmarks and a test suite)
        self.warm_up_timeout = max(WARM_UP_TIMEOUT_S, pose_timeout)
        self.attempts = 3  # a seed fails after this many timeouts on any workers
        port = free_port()
        first = listen or f"tcp/127.0.0.1:{port}"
        host = first.rsplit(":", 1)[0]
        self.buses: list[Bus] = []
        self.procs: list[subprocess.Popen] = []
        self._up = [threading.Event() for _ in self.run_ids]
        try:  # whatever goes wrong while starting, nothing is left running
            # every session also listens on a port of its own, so that gossip connects
            # the peers directly (one hop), as launch.py's unsecured stack does
            for i, rid in enumerate(self.run_ids):
                bus = Bus(BusConfig(run_id=rid, source="bench",
                                    listen=(first,) if i == 0 else (f"{host}:0",),
                                    connect=() if i == 0 else (first,),
                                    allow_remote=listen is not None))
                self.buses.append(bus)
                bus.subscribe(topics.STATUS, self._on_status(i))
            for rid in self.run_ids[:workers]:
                self.procs.append(subprocess.Popen(
                    [sys.executable, "-m", "services.planner", "--run-id", rid,
                     "--connect", first, "--listen", f"{host}:0",
                     *(["--allow-remote"] if listen else [])], cwd=ROOT,
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            self._wait_up(startup_timeout)
        except BaseException:
            self.close()
            raise

    def _wait_up(self, timeout: float) -> None:
        """Until every worker has beaten once; a local one that exits is an error."""
        deadline = time.monotonic() + timeout
        while not all(up.is_set() for up in self._up):
            dead = [self.run_ids[i] for i, p in enumerate(self.procs) if p.poll() is not None]
            if dead:
                raise PoolError(f"planner worker(s) {', '.join(dead)} exited at start-up")
            if time.monotonic() > deadline:
                late = [r for r, up in zip(self.run_ids, self._up, strict=True)
                        if not up.is_set()]
                raise PoolError(f"planner worker(s) {', '.join(late)} did not come up "
                                f"within {timeout:g} s")
            time.sleep(0.2)

    def _on_status(self, i: int) -> Callable:
        def on_status(_env, status: Status) -> None:
            if status.service == "planner":
                self._up[i].set()
        return on_status

    def warm_up(self, request: StudyRequest) -> None:
        """Have every worker build the planners ``request`` needs (before the clock of
        a throughput starts); a worker that fails it is an error."""
        def ask(bus: Bus, errors: list[str]) -> None:
            try:
                _, reply = bus.query(topics.STUDY_REQUEST, request,
                                     timeout=self.warm_up_timeout)
                if reply.error:
                    errors.append(f"{bus.config.run_id}: {reply.error}")
            except Exception as exc:
                errors.append(f"{bus.config.run_id}: {exc}")
        errors: list[str] = []
        threads = [threading.Thread(target=ask, args=(b, errors)) for b in self.buses]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise PoolError("warm-up failed: " + "; ".join(errors))

    def run(self, seeds: list[int], request: Callable[[int], StudyRequest],
            on_row: Callable[[dict], None]) -> list[int]:
        """Ask for every seed of ``seeds`` (``request(seed)``), each row to ``on_row``
        (from the worker threads); returns the seeds that failed: raised in the planner,
        or timed out :attr:`attempts` times. A worker that times out twice in a row
        stops (its seed goes back to the others)."""
        todo: queue.SimpleQueue[int] = queue.SimpleQueue()
        for s in seeds:
            todo.put(s)
        failed: list[int] = []
        tries: dict[int, int] = {}
        lock = threading.Lock()

        def fail(seed: int, why: str) -> None:
            with lock:
                failed.append(seed)
            log.error("seed %d failed: %s", seed, why)

        def work(bus: Bus) -> None:
            timeouts = 0
            while timeouts < 2:
                try:
                    seed = todo.get_nowait()
                except queue.Empty:
                    return
                try:
                    _, reply = bus.query(topics.STUDY_REQUEST, request(seed),
                                         timeout=self.pose_timeout)
                except QueryError as exc:
                    timeouts += 1
                    with lock:
                        tries[seed] = tries.get(seed, 0) + 1
                        again = tries[seed] < self.attempts
                    if again:
                        todo.put(seed)
                    else:
                        fail(seed, f"no answer in {self.attempts} tries: {exc}")
                    continue
                except Exception as exc:  # nothing may lose a seed
                    fail(seed, f"{type(exc).__name__}: {exc}")
                    continue
                timeouts = 0
                if reply.error:
                    fail(seed, f"raised in the planner: {reply.error}")
                    continue
                try:
                    row = json.loads(reply.row_json)
                    row["worker"] = bus.config.run_id  # which planner answered
                    on_row(row)
                except Exception as exc:
                    fail(seed, f"{type(exc).__name__}: {exc}")
            log.error("worker %s stopped after two timeouts in a row", bus.config.run_id)

        threads = [threading.Thread(target=work, args=(b,), daemon=True) for b in self.buses]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        while True:  # seeds left when every worker stopped
            try:
                failed.append(todo.get_nowait())
            except queue.Empty:
                return sorted(failed)

    def close(self) -> None:
        """Stop the workers and close the sessions."""
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        for b in self.buses:
            b.close()

    def __enter__(self) -> PlannerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
