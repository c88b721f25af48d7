"""The faults the launcher carries out itself: kill/term a service at an episode sim time."""

from __future__ import annotations

import logging
import signal
import threading
import time

from common.faults import Fault, for_service
from launcher.observer import Observer
from launcher.supervisor import Supervisor

log = logging.getLogger(__name__)

#: fault kind -> the signal sent to the service's process group
SIGNALS = {"kill": signal.SIGKILL, "term": signal.SIGTERM}


class FaultInjector:
    """Fires the faults at their episode sim times through the supervisor.

    What a fault does to the run, by service (the supervisor restarts each one):
    vision / estimator -- the estimate keeps its last value until the restarted service
    measures again, the controller goes on with the plan it has; planner -- no online
    updates until it is back, the controller goes on with the last plan/update;
    controller -- meanwhile the sim holds (watchdog / missed lockstep deadlines); the
    restarted controller reports that it has no plan, the planner's online loop re-sends
    the reference it had, and the controller joins it if the arm is still near it
    (services.controller.acceptance.RESUME_TOLERANCE), else it holds the arm and the grasp
    fails safely; sim -- the physics state lives in the sim process, so the episode
    cannot go on: the run is ended as lost.
    """

    def __init__(self, faults: list[Fault], sup: Supervisor, obs: Observer,
                 t_wall0: float) -> None:
        self.pending = sorted(for_service(faults, "launch"), key=lambda f: f.t0)
        # the services carry out their own faults (``--fault``); listed here as injected
        self.injected: list[dict] = [
            {"fault": f.spec(), "kind": f.kind, "service": f.service, "t_sim_requested": f.t0,
             "t_sim_end": None if f.t1 == float("inf") else f.t1}
            for f in faults if f.service != "launch"]
        self.sup, self.obs, self.t_wall0 = sup, obs, t_wall0
        self.episode_lost: str | None = None
        self._killing_sim = False  # an injected sim kill names its own reason
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="faults", daemon=True)

    def start(self) -> None:
        """Start firing (fault times are sim times of the episode under way)."""
        if self.pending:
            self._thread.start()

    def stop(self) -> None:
        """Stop firing; faults not yet due stay in ``pending``."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def lost(self) -> str | None:
        """Why the episode cannot go on, else None: the sim was killed by a fault, or
        its process exited by itself and was restarted (a crash: the physics state of
        the episode is gone with it, and a deterministic lockstep would wait for it
        until ``--execute-timeout``)."""
        if (self.episode_lost is None and not self._killing_sim
                and self.sup.restarts().get("sim", 0) > 0):
            exits = [what for _, name, what in self.sup.events
                     if name == "sim" and what.startswith("exited")]
            self.episode_lost = ("the sim process " + (exits[0] if exits else "exited")
                                 + " and was restarted: the episode's world is gone")
        return self.episode_lost

    def _loop(self) -> None:
        while self.pending and not self._stop.wait(0.005):
            t = self.obs.sim_time()
            while self.pending and t >= self.pending[0].t0:
                self._fire(self.pending.pop(0), t)

    def _fire(self, fault: Fault, t: float) -> None:
        pid = self.sup.pid(fault.target)
        self._killing_sim = self._killing_sim or fault.target == "sim"  # its reason below
        self.sup.kill(fault.target, SIGNALS[fault.kind])
        entry = {"fault": fault.spec(), "kind": fault.kind,
                 "service": fault.target, "pid": pid, "t_sim_requested": fault.t0,
                 "t_sim": t, "wall_time": time.time(),
                 "t_wall_since_start": time.monotonic() - self.t_wall0}
        self.injected.append(entry)
        log.warning("fault injected: %s at sim %.3f s (pid %d)", entry["fault"], t, pid)
        if fault.target == "sim":
            # let the supervisor restart it (so that the restart is counted and the new
            # process is stopped with the others), then end the episode
            n0 = self.sup.restarts()["sim"]
            deadline = time.monotonic() + 3.0
            while self.sup.restarts()["sim"] == n0 and time.monotonic() < deadline:
                time.sleep(0.05)
            self.episode_lost = (f"the sim was killed at sim time {t:.2f} s ({entry['fault']}): "
                                 "the episode's physics state is lost")
