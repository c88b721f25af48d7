"""The controller node: ``ControllerCore`` on the Zenoh bus.

Every joint state (1 kHz, stamp t_k) is answered at once with the torque for step
k = round(t_k / 1 ms); finger set-points go out every 20 ms of sim time. Plans and
online updates arrive on their topics. When sim time runs backwards (a new episode)
the plan is dropped and the arm held until a new plan arrives. A heartbeat thread
reports the counters and a stale joint-state stream (no state for ``state_timeout``
wall seconds) as ``degraded``.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from common.bus import Bus
from schemas import topics
from schemas.envelope import Envelope
from schemas.planning import Plan, TrajectoryUpdate
from schemas.robot import FingerVelocityCommand, JointState, JointTorqueCommand
from schemas.system import Status
from services.controller.core import ControllerCore, ControllerError

log = logging.getLogger(__name__)
TIME_STEP = 1e-3  # [s] the sim's physics step


class ControllerNode:
    """Subscribes joint states, plans and updates; publishes torques and finger commands."""

    def __init__(self, bus: Bus, core: ControllerCore, status_period: float = 0.5,
                 state_timeout: float = 0.2) -> None:
        self.bus, self.core = bus, core
        self._lock = threading.Lock()
        self._pub_tau = bus.publisher(topics.TORQUE)
        self._pub_finger = bus.publisher(topics.FINGER_VELOCITY)
        self._pub_status = bus.publisher(topics.STATUS.resolve(service="controller"))
        self._last_stamp: float | None = None
        self._last_state_wall = time.monotonic()
        self.state_timeout = state_timeout
        self.counters = {"episodes": 0, "compute_us_max": 0}
        bus.subscribe(topics.JOINT_STATE, self._on_state)
        bus.subscribe(topics.PLAN, self._on_plan)
        bus.subscribe(topics.UPDATE, self._on_update)
        self._stop = threading.Event()
        self._status_period = status_period
        self._heartbeat = threading.Thread(target=self._beat, daemon=True)
        self._heartbeat.start()

    def _on_state(self, env: Envelope, msg: JointState) -> None:
        t0 = time.perf_counter()
        with self._lock:
            if self._last_stamp is not None and env.stamp < self._last_stamp - 1e-9:
                self.core.reset()
                self.counters["episodes"] += 1
            self._last_stamp = env.stamp
            self._last_state_wall = time.monotonic()
            cmd = self.core.on_joint_state(env.stamp, np.asarray(msg.q), np.asarray(msg.qd),
                                           np.asarray(msg.q_h))
        step = int(round(env.stamp / TIME_STEP))
        self._pub_tau.put(JointTorqueCommand(tau=cmd.tau, step=step), stamp=env.stamp)
        if cmd.finger_setpoint is not None:
            self._pub_finger.put(FingerVelocityCommand(qd_h=cmd.finger_setpoint), stamp=env.stamp)
        us = int((time.perf_counter() - t0) * 1e6)
        self.counters["compute_us_max"] = max(self.counters["compute_us_max"], us)

    def _on_plan(self, _env: Envelope, plan: Plan) -> None:
        with self._lock:
            now = self._last_stamp
            starts = [s.t_start for s in plan.segments]
            if not starts or (now is not None and min(starts) < now - 1e-6):
                # a plan that starts in the past would make the reference jump
                self.core.counters["plans_rejected"] += 1
                log.warning("plan %d rejected: starts at %s, now %s", plan.revision,
                            min(starts) if starts else None, now)
                return
            try:
                self.core.set_plan(plan)
            except ControllerError as exc:
                log.warning("plan rejected: %s", exc)

    def _on_update(self, _env: Envelope, update: TrajectoryUpdate) -> None:
        with self._lock:
            now = self._last_stamp or 0.0
            try:
                self.core.add_update(update, now)
            except ControllerError as exc:
                log.info("update rejected: %s", exc)

    def status(self) -> Status:
        """The heartbeat message."""
        with self._lock:
            counters = {**self.core.counters, **self.core.reference.counters, **self.counters}
            stale = time.monotonic() - self._last_state_wall > self.state_timeout
            no_plan = self.core.reference.robot is None
        state = "degraded" if stale or no_plan else "ok"
        message = "; ".join(m for m, on in (("joint states stale", stale),
                                            ("no plan: holding", no_plan)) if on)
        return Status(service="controller", state=state, message=message, counters=counters)

    def _beat(self) -> None:
        while not self._stop.wait(self._status_period):
            try:
                self._pub_status.put(self.status(), stamp=self._last_stamp or 0.0)
            except Exception:  # the heartbeat must never kill the node
                log.exception("heartbeat failed")

    def stop(self) -> None:
        """End the heartbeat thread."""
        self._stop.set()
