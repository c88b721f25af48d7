"""The controller node: ``ControllerCore`` on the Zenoh bus.

Every joint state (1 kHz, stamp t_k) is answered at once with the torque for step
k = round(t_k / 1 ms); finger set-points go out every 20 ms of sim time. Plans and
online updates arrive on their topics. When sim time runs backwards (a new episode)
the plan is dropped and the arm held until a new plan arrives. A heartbeat thread
reports the counters and a stale joint-state stream (no state for ``state_timeout``
wall seconds) as ``degraded``.

Revision feedback: the status (``status/controller``) is also published at once after
every plan or update it handled, with the counters ``revision_accepted`` (newest
accepted revision, pending or applied), ``revision_active`` (the one being executed)
and ``revision_seen`` (newest received), -1 for none. The planner's online loop bases
its next update on ``revision_accepted`` (so one rejected update does not make every
later one stale). Rejections are counted by reason: ``rejected_duplicate``,
``rejected_out_of_order``, ``rejected_stale``, ``rejected_past``,
``rejected_non_finite``, ``rejected_malformed``, ``rejected_jump``.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from common.bus import Bus
from models.params import LIMITS
from schemas import topics
from schemas.envelope import Envelope
from schemas.planning import Plan, TrajectoryUpdate
from schemas.robot import FingerVelocityCommand, JointState, JointTorqueCommand
from schemas.system import Status
from services.controller.core import ControllerCore, ControllerError
from services.controller.reference import PlanReferenceError, resume_mismatch

log = logging.getLogger(__name__)
TIME_STEP = 1e-3  # [s] the sim's physics step
#: a plan under way is joined after a restart only this close to the measured state:
#: (position [rad], velocity [rad/s]); further off, the arm stays held
RESUME_TOLERANCE = (0.05, 0.5)


def revision_counters(accepted: int | None, active: int | None, seen: int | None
                      ) -> dict[str, int]:
    """The revision feedback as status counters (-1: none)."""
    return {"revision_accepted": -1 if accepted is None else accepted,
            "revision_active": -1 if active is None else active,
            "revision_seen": -1 if seen is None else seen}


class ControllerNode:
    """Subscribes joint states, plans and updates; publishes torques and finger commands."""

    def __init__(self, bus: Bus, core: ControllerCore, status_period: float = 0.5,
                 state_timeout: float = 0.2, recorder: Any = None,
                 record_period: float = 0.02) -> None:
        self.bus, self.core = bus, core
        # Rerun (common.recording.Recorder or None): torques vs limits every
        # record_period [s sim] (50 Hz), buffered in the 1 kHz path, sent by the heartbeat
        self.recorder = recorder if recorder is not None and recorder.enabled else None
        self.record_period = record_period
        self._rec_buf: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._rec_next_t = -np.inf
        self.recorded_samples = 0  # torque samples sent to the recording
        self._lock = threading.Lock()
        self._pub_tau = bus.publisher(topics.TORQUE)
        self._pub_finger = bus.publisher(topics.FINGER_VELOCITY)
        self._pub_status = bus.publisher(topics.STATUS.resolve(service="controller"))
        self._last_stamp: float | None = None
        self._last_state_wall = time.monotonic()
        self.state_timeout = state_timeout
        self.counters = {"episodes": 0, "compute_us_max": 0, "plans_resumed": 0}
        self._last_q: np.ndarray | None = None  # [rad] newest measured joints
        self._last_qd: np.ndarray | None = None  # [rad/s]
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
            self._last_q, self._last_qd = np.asarray(msg.q), np.asarray(msg.qd)
            cmd = self.core.on_joint_state(env.stamp, self._last_q, self._last_qd,
                                           np.asarray(msg.q_h))
            if self.recorder is not None and env.stamp >= self._rec_next_t:
                self._rec_next_t = env.stamp + self.record_period - 1e-9
                self._rec_buf.append((env.stamp, np.asarray(cmd.tau, dtype=float).copy(),
                                      self.core.last_tracking_error.copy()))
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
            if not starts or (now is not None and min(starts) < now - 1e-6
                              and not self._can_resume(plan, now)):
                # a plan that starts in the past would make the reference jump
                self.core.counters["plans_rejected"] += 1
                log.warning("plan %d rejected: starts at %s, now %s", plan.revision,
                            min(starts) if starts else None, now)
                return
            try:
                self.core.set_plan(plan)
            except ControllerError as exc:
                log.warning("plan rejected: %s", exc)
        self._feedback()

    def _can_resume(self, plan: Plan, now: float) -> bool:
        """A restarted controller (no plan yet) joins a plan already under way when its
        reference at ``now`` is where the arm is (``RESUME_TOLERANCE``): the planner
        re-sends the current reference after a restart. Counted as ``plans_resumed``."""
        if self.core.reference.robot is not None or self._last_q is None:
            return False
        try:
            why = resume_mismatch(plan, now, self._last_q, self._last_qd, RESUME_TOLERANCE)
        except (PlanReferenceError, ValueError) as exc:
            why = str(exc)
        if why is not None:
            log.warning("plan %d cannot be resumed: %s", plan.revision, why)
            return False
        self.counters["plans_resumed"] += 1
        log.warning("plan %d resumed at t = %.3f s (it started at %.3f s)", plan.revision,
                    now, min(s.t_start for s in plan.segments))
        return True

    def _on_update(self, _env: Envelope, update: TrajectoryUpdate) -> None:
        with self._lock:
            now = self._last_stamp or 0.0
            try:
                self.core.add_update(update, now)
            except ControllerError as exc:
                log.info("update %d rejected: %s", update.revision, exc)
        self._feedback()

    def _feedback(self) -> None:
        """The status at once: the planner learns the accepted revision (module doc)."""
        try:
            self._pub_status.put(self.status(), stamp=self._last_stamp or 0.0)
        except Exception:  # feedback is best effort; the heartbeat repeats it
            log.exception("revision feedback failed")

    def status(self) -> Status:
        """The heartbeat message."""
        with self._lock:
            ref = self.core.reference
            counters = {**self.core.counters, **ref.counters, **self.counters,
                        **revision_counters(ref.accepted_revision, ref.revision,
                                            ref.seen_revision)}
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
            self._flush_recording()

    def _flush_recording(self) -> None:
        """Send the buffered torques [N m] with their limits (Table A.8) and the
        tracking error [rad] as Rerun columns (``plots/controller/...``)."""
        if self.recorder is None:
            return
        with self._lock:
            buf, self._rec_buf = self._rec_buf, []
        if not buf:
            return
        self.recorded_samples += len(buf)
        try:
            import rerun as rr

            t = np.array([b[0] for b in buf])
            tau = np.array([b[1] for b in buf])
            err = np.array([b[2] for b in buf])
            limit = np.asarray(LIMITS.tau_max)
            idx = [rr.TimeColumn("sim_time", duration=t)]
            stream = self.recorder.stream
            for i in range(7):
                base = f"plots/controller/torque/j{i + 1}"
                rr.send_columns(f"{base}/tau", indexes=idx,
                                columns=rr.Scalars.columns(scalars=tau[:, i]), recording=stream)
                for sign, name in ((1.0, "limit_hi"), (-1.0, "limit_lo")):
                    rr.send_columns(f"{base}/{name}", indexes=idx,
                                    columns=rr.Scalars.columns(
                                        scalars=np.full(len(t), sign * limit[i])),
                                    recording=stream)
                rr.send_columns(f"plots/controller/tracking_error/j{i + 1}", indexes=idx,
                                columns=rr.Scalars.columns(scalars=err[:, i]),
                                recording=stream)
        except Exception:  # logging must never break the controller
            log.exception("recording failed")

    def stop(self) -> None:
        """End the heartbeat thread (and flush the recording)."""
        self._stop.set()
        self._heartbeat.join(timeout=2.0)
        self._flush_recording()
