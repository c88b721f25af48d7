"""The controller node: ``ControllerCore`` on the Zenoh bus.

Every joint state (1 kHz, stamp t_k) is answered at once with the torque for step
k = round(t_k / 1 ms); finger set-points go out every 20 ms of sim time. With the sim's
control link (``link``, :mod:`common.bus.control_link`) the joint states come in and the
torques go out on the link only, never through the router. Plans and
online updates arrive on their topics and are judged by the core (acceptance policy:
:mod:`services.controller.acceptance`). When sim time runs backwards (a new episode)
the core drops the plan and the arm is held until a new plan arrives. A heartbeat
thread reports the counters and a stale joint-state stream (no state for
``state_timeout`` wall seconds) as ``degraded``.

Revision feedback: a typed ``RevisionAck`` on ``controller/revision_ack`` at once after
every plan or update it handled (the revision, accepted or rejected with its named
reason, and the revisions accepted, active and seen), and as a ``report`` with every
heartbeat, so that the planner sees a restarted controller before it handles anything.
The planner's online loop bases its next update on ``accepted`` (so one rejected update
does not make every later one stale). The heartbeat's counters keep the same figures
(``revision_accepted``, ``revision_active``, ``revision_seen``, -1 for none) and the
rejections by reason (``rejected_duplicate``, ``rejected_out_of_order``,
``rejected_stale``, ``rejected_past``, ``rejected_non_finite``, ``rejected_malformed``,
``rejected_jump``) for the observer, and the decode counters of each subscribed key
(:func:`common.node.subscription_counters` with the prefixes ``joint_state_``,
``plan_``, ``update_``: ``..._received``, ``..._decode_errors``,
``..._decode_errors_<reason>``, ``..._gaps``, ``..._callback_errors``).

Deterministic lockstep (``sync``, issue 19, :mod:`common.sync`): the joint states are
answered in order by a worker thread. Before it answers the state of sim time t it
waits until the planner's progress (``planner/progress``) has reached
t - :data:`common.sync.HANDLE_LOOKAHEAD` (at most ``sync.timeout`` [s wall], then it goes
on, counted as ``sync_timeouts``), and it handles the plans and updates stamped up to
that time then, at the step of t, whenever they arrived; the revision feedback goes
out from there. So every plan and update takes effect at a step fixed in sim time.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np

from common.bus import BusLike
from common.node import Heartbeat, WaitingNode, subscription_counters
from common.recording import Recorder
from common.sync import HANDLE_LOOKAHEAD, ProgressGate, SyncConfig, after_first_reset
from models.params import LIMITS, TIME_STEP
from schemas import topics
from schemas.envelope import Envelope
from schemas.planning import Plan, RevisionAck, TrajectoryUpdate
from schemas.robot import FingerVelocityCommand, JointState, JointTorqueCommand
from schemas.system import Status, SyncProgress
from services.controller.core import ControllerCore, ControllerError

__all__ = ["ControllerNode"]

log = logging.getLogger(__name__)


class ControllerNode(WaitingNode):
    """Subscribes joint states, plans and updates; publishes torques and finger commands."""

    def __init__(self, bus: BusLike, core: ControllerCore, status_period: float = 0.5,
                 state_timeout: float = 0.2, recorder: Recorder | None = None,
                 record_period: float = 0.02, sync: SyncConfig | None = None,
                 link: BusLike | None = None) -> None:
        super().__init__()
        self.sync = sync or SyncConfig()
        self._gate = ProgressGate()  # the planner's progress (sync)
        #: sync: plans and updates waiting for their step: (episode of the newest state
        #: when it came, stamp [s sim], message)
        self._waiting: list[tuple[int | None, float, Plan | TrajectoryUpdate]] = []
        self._episode: int | None = None  # of the state being answered
        self._episode_received: int | None = None  # of the newest state received
        self._inbox: deque[tuple[Envelope, JointState]] = deque()
        self._inbox_cv = threading.Condition()
        self._stopping = threading.Event()
        self._answered: tuple[int, float] = (-1, -np.inf)  # sync: (episode, stamp) last
        self.bus, self.core = bus, core
        # Rerun: torques vs limits every record_period [s sim] (50 Hz), buffered in the
        # 1 kHz path, sent by the heartbeat
        self.recorder = recorder if recorder is not None and recorder.enabled else None
        self.record_period = record_period
        self._rec_buf: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._rec_next_t = -np.inf
        self.recorded_samples = 0  # torque samples sent to the recording
        self._lock = threading.Lock()
        #: the control path: the sim's direct link when there is one (its joint states
        #: come in there and the torques go out there only), else the bus
        control = link if link is not None else bus
        self._pub_tau = control.publisher(topics.TORQUE)
        self._pub_finger = bus.publisher(topics.FINGER_VELOCITY)
        self._pub_ack = bus.publisher(topics.REVISION_ACK)
        self._last_stamp: float | None = None
        self._last_state_wall = time.monotonic()
        self.state_timeout = state_timeout
        self.counters = {"compute_us_max": 0}
        self._last_q: np.ndarray | None = None  # [rad] newest measured joints
        self._last_qd: np.ndarray | None = None  # [rad/s]
        self.heartbeat = Heartbeat(bus, "controller", self.status,
                                   lambda: self._last_stamp or 0.0, status_period)
        #: heartbeat counter prefix -> subscription (its decode counters are reported)
        self._subs = {"joint_state": control.subscribe(topics.JOINT_STATE, self._on_state),
                      "plan": bus.subscribe(topics.PLAN, self._on_plan),
                      "update": bus.subscribe(topics.UPDATE, self._on_update)}
        self._worker: threading.Thread | None = None
        if self.sync.enabled:
            self._subs["planner_progress"] = bus.subscribe(topics.PLANNER_PROGRESS,
                                                           self._on_progress)
            self._worker = threading.Thread(target=self._run_sync, daemon=True,
                                            name="controller sync")
            self._worker.start()
        self.heartbeat.start(also=self._beat)

    def _on_state(self, env: Envelope, msg: JointState) -> None:
        if self.sync.enabled:
            with self._inbox_cv:
                self._inbox.append((env, msg))
                self._episode_received = msg.episode
                self._inbox_cv.notify_all()
            return
        self._answer(env, msg)

    def _on_progress(self, _env: Envelope, msg: SyncProgress) -> None:
        self._gate.advance(msg.episode, msg.stamp, msg.final)

    def _run_sync(self) -> None:
        """The deterministic lockstep's answers, in order (module docstring)."""
        while not self._stopping.is_set():
            with self._inbox_cv:
                self._inbox_cv.wait_for(lambda: bool(self._inbox) or self._stopping.is_set(),
                                        timeout=0.5)
                if not self._inbox:
                    continue
                env, msg = self._inbox.popleft()
            if (msg.episode, env.stamp) <= self._answered:
                continue  # a state the sim sent again: answered already
            target = env.stamp - HANDLE_LOOKAHEAD  # nothing is stamped before 0
            try:
                # before the first reset nothing waits for the launcher
                gated = after_first_reset(msg.episode) and target >= 0
                if gated and not self._gate.wait(msg.episode, target, self.sync.timeout,
                                                 self._stopping):
                    if not self._stopping.is_set():
                        log.warning("controller: no planner progress to %.3f s within %.0f s",
                                    env.stamp - HANDLE_LOOKAHEAD, self.sync.timeout)
                self._answer(env, msg)
                self._answered = (msg.episode, env.stamp)  # (a failed one is tried again)
            except Exception:  # one bad step must not end the worker
                log.exception("controller: a synchronised step failed")

    def _take_waiting(self, stamp: float, episode: int) -> list[RevisionAck]:
        """sync: handle the plans and updates stamped up to ``stamp`` -
        HANDLE_LOOKAHEAD, in arrival order, at this step (lock held); their acks."""
        if episode != self._episode:  # a new episode: what came in an old one is void
            self._episode = episode
            self._waiting = [w for w in self._waiting if w[0] is not None and w[0] >= episode]
        limit = stamp - HANDLE_LOOKAHEAD + 1e-9
        due = [m for e, s, m in self._waiting if e == episode and s <= limit]
        self._waiting = [w for w in self._waiting if not (w[0] == episode and w[1] <= limit)]
        return [self._handle_plan(m) if isinstance(m, Plan) else self._handle_update(m)
                for m in due]

    def _answer(self, env: Envelope, msg: JointState) -> None:
        """The torque (and finger set-point) for the joint state of step k."""
        t0 = time.perf_counter()
        acks: list[RevisionAck] = []
        with self._lock:
            self._last_stamp = env.stamp
            self._last_state_wall = time.monotonic()
            self._last_q, self._last_qd = np.asarray(msg.q), np.asarray(msg.qd)
            if self.sync.enabled:
                acks = self._take_waiting(env.stamp, msg.episode)
            cmd = self.core.on_joint_state(env.stamp, self._last_q, self._last_qd,
                                           np.asarray(msg.q_h))
            if self.recorder is not None and env.stamp >= self._rec_next_t:
                self._rec_next_t = env.stamp + self.record_period - 1e-9
                self._rec_buf.append((env.stamp, np.asarray(cmd.tau, dtype=float).copy(),
                                      self.core.last_tracking_error.copy()))
        step = int(round(env.stamp / TIME_STEP))
        self._pub_tau.put(JointTorqueCommand(tau=cmd.tau, step=step, qd_h=cmd.finger_setpoint),
                          stamp=env.stamp)
        if cmd.finger_setpoint is not None:
            self._pub_finger.put(FingerVelocityCommand(qd_h=cmd.finger_setpoint), stamp=env.stamp)
        us = int((time.perf_counter() - t0) * 1e6)
        self.counters["compute_us_max"] = max(self.counters["compute_us_max"], us)
        for ack in acks:
            self._feedback(ack)

    def _on_plan(self, env: Envelope, plan: Plan) -> None:
        with self._lock:
            if self.sync.enabled:
                self._waiting.append((self._episode_received, env.stamp, plan))
                return
            ack = self._handle_plan(plan)
        self._feedback(ack)

    def _handle_plan(self, plan: Plan) -> RevisionAck:
        """Offer ``plan`` to the core at the newest joint state (lock held)."""
        reason = ""
        try:
            decision = self.core.offer_plan(plan, self._last_stamp, self._last_q,
                                            self._last_qd)
        except ControllerError as exc:
            log.warning("plan rejected: %s", exc)
            reason = exc.reason
        else:
            if not decision.accept:
                log.warning("plan %d rejected: %s", plan.revision, decision.reason)
                reason = "plan_in_past"
            elif decision.resumed:
                log.warning("plan %d %s", plan.revision, decision.reason)
        return self.core.revision_ack(plan.revision, reason)

    def _on_update(self, env: Envelope, update: TrajectoryUpdate) -> None:
        with self._lock:
            if self.sync.enabled:
                self._waiting.append((self._episode_received, env.stamp, update))
                return
            ack = self._handle_update(update)
        self._feedback(ack)

    def _handle_update(self, update: TrajectoryUpdate) -> RevisionAck:
        """Offer ``update`` to the core at the newest joint state (lock held)."""
        reason = ""
        now = self._last_stamp or 0.0
        try:
            self.core.add_update(update, now)
        except ControllerError as exc:
            log.info("update %d rejected: %s", update.revision, exc)
            reason = exc.reason or "rejected"
        return self.core.revision_ack(update.revision, reason)

    def _feedback(self, ack: RevisionAck) -> None:
        """The revision feedback at once (module doc), and the status with it."""
        self._pub_ack.put(ack, stamp=self._last_stamp or 0.0)
        self.heartbeat.publish()

    def _beat(self) -> None:
        """With every heartbeat: the revision report and the recording."""
        with self._lock:
            ack = self.core.revision_ack()
        self._pub_ack.put(ack, stamp=self._last_stamp or 0.0)
        self._flush_recording()

    def subscription_counters(self) -> dict[str, int]:
        """The decode counters of the subscribed keys, as heartbeat counters."""
        out: dict[str, int] = {}
        for name, sub in self._subs.items():
            out.update(subscription_counters(sub.counters, f"{name}_"))
        return out

    def status(self) -> Status:
        """The heartbeat message: the core's and the node's counters and the decode
        counters of the subscribed keys."""
        subs = self.subscription_counters()
        with self._lock:
            counters = {**self.core.status_counters(), **self.counters, **subs}
            if self.sync.enabled:
                counters.update(self._gate.counters)
                counters["sync_waiting_revisions"] = len(self._waiting)
            stale = time.monotonic() - self._last_state_wall > self.state_timeout
            no_plan = not self.core.has_plan
        state = "degraded" if stale or no_plan else "ok"
        message = "; ".join(m for m, on in (("joint states stale", stale),
                                            ("no plan: holding", no_plan)) if on)
        return Status(service="controller", state=state, message=message, counters=counters)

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

    def close(self) -> None:
        """End the heartbeat thread (and the sync worker) and flush the recording."""
        self.stop()
        self._stopping.set()
        self._gate.wake()
        with self._inbox_cv:
            self._inbox_cv.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
        self.heartbeat.stop()
        self._flush_recording()
