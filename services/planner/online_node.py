"""The online update loop of the planner process (Sec. 4.5) on the Zenoh bus.

After a plan is made (``PlannerNode.handle``), ``OnlineUpdateLoop.start`` arms the
schedule. Every valid ``ObjectPoseEstimate`` (topics.OBJECT_POSE, sim-time stamp
t_act) that differs from the pose the current reference was made for triggers, on a
worker thread (the offline queryable stays responsive):

- while t_act < 0.9 T1: an update of segment 1 from t_act + dt' (``update_approach``);
- then, once: segments 2 and 3 for the pose of the final segment 1
  (``update_grasp_retreat``), retried on later estimates until the grasp starts;
- a moving object (issue 17): then the rest of segment 2 and segment 3 while the swing
  runs (``services.planner.online.swing``).

Each update is verified (joint, velocity, full-RNEA torque and image limits) before it
is published as ``TrajectoryUpdate`` on topics.UPDATE with base_revision = the
revision it modifies, a new revision from the node's counter and ``compute_wall_ms``
(IK + QP + re-interpolation); a failed IK, QP or verification keeps the previous
reference and is counted. Only the newest estimate is processed (older: skipped, counted).

Revision feedback (the controller's ``RevisionAck``: ``accepted``, ``seen``): the loop
keeps the state of each revision it published and builds on its own newest one; when a
revision of that chain was handled but not accepted, it rolls back to the controller's
accepted one (``updates_rebased``): a rejected update costs at most those in flight.

Injected faults (``common.faults``, planner kinds, at the estimate's t_act):
``update_fail``; the wire faults: :mod:`services.planner.online_wire`.

A moving object (``moving``, issue 17): an estimate with a velocity is predicted to T1
(:mod:`services.planner.moving`), and the updates aim there.

Online updates off (``enabled=False``, ``launch.py --no-online-updates``): the offline
plan only; heartbeat ``online_updates_enabled`` (1/0), ``estimates_ignored_offline``.

Deterministic lockstep (``sync``, issue 19, :mod:`common.sync`): every estimate is
taken in order on a worker thread, once the launcher's progress has reached its stamp s
(``launch/progress``, after the first reset request) and with the controller's feedback
as of s (:mod:`services.planner.online_feedback`); a plan asked on the estimate s_plan
handles the valid ones after it (a re-plan is armed once the older ones are taken).
Then the loop publishes its progress (``planner/progress``, in the lane of the
updates), which the controller waits for.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from common.bus import BusLike
from common.faults import Fault, active
from common.recording import Recorder
from common.sync import HANDLE_LOOKAHEAD, ProgressGate, SyncConfig, after_first_reset
from schemas import topics
from schemas.envelope import Envelope
from schemas.perception import ObjectPoseEstimate
from schemas.planning import Plan, RevisionAck
from schemas.system import SyncProgress
from services.planner.moving import Observation, aim, observation
from services.planner.online import OnlineUpdater, UpdateOutcome
from services.planner.online.snapshot import Snapshot, pose_change
from services.planner.online.swing import swing_open, swing_over, swing_update_for
from services.planner.online_feedback import SyncFeedback
from services.planner.online_log import log_regrasp, log_update_curves, record_update
from services.planner.online_wire import UpdateWire

__all__ = ["OnlineUpdateLoop", "log_regrasp", "log_update_curves"]

log = logging.getLogger(__name__)

HISTORY = 64  # revisions whose state is kept for a rollback
#: the loop's heartbeat counters (all start at 0; ``online_updates_enabled`` too)
COUNTERS = ("updates_published", "updates_failed_ik", "updates_failed_qp",
            "updates_failed_verify", "updates_failed_horizon", "updates_failed_fault",
            "estimates_skipped", "update_ms_max", "updates_rebased", "updates_regrasped",
            "updates_failed_regrasp_swing", "revision_feedback", "fault_stale_copies",
            "fault_duplicates", "fault_reordered", "fault_released_late",
            "wire_offsets_refused", "plans_resent", "estimates_ignored_offline")


class OnlineUpdateLoop:
    """Streams trajectory updates for the newest plan while the estimate moves.

    Args:
        bus: the planner's bus.
        next_revision: returns a fresh revision number (shared with the plans).
        updater: the pure update computation (built here when None; the QPs are set
            up once).
        min_change: (position [m], rotation [rad]) below which an estimate is taken
            as unchanged (EKF jitter must not stream updates).
        faults: the planner's injected faults (module docstring).
        recorder: each update's joint curves go into it (None or disabled: not logged).
        publish_plan: re-sends the reference to a restarted controller.
        enabled: False: the offline plan only (module docstring; ``set_enabled``).
    """

    def __init__(self, bus: BusLike, next_revision: Callable[[], int],
                 updater: OnlineUpdater | None = None,
                 min_change: tuple[float, float] = (2e-4, np.deg2rad(0.05)),
                 faults: list[Fault] | None = None, recorder: Recorder | None = None,
                 publish_plan: Callable[[Plan, float], None] | None = None,
                 enabled: bool = True, sync: SyncConfig | None = None,
                 moving: bool = False) -> None:
        self.updater = updater or OnlineUpdater()
        self.moving = moving  # aim at the predicted pose of a moving object (issue 17)
        self.publish_plan = publish_plan  # re-sends the reference to a restarted controller
        self.next_revision = next_revision
        self.min_change = min_change
        self._faults: list[Fault] = list(faults or [])
        self.recorder = recorder
        self.counters = {**dict.fromkeys(COUNTERS, 0), "online_updates_enabled": int(enabled)}
        self.last_update_ms: list[float] = []
        self._pub = bus.publisher(topics.UPDATE)
        self._cv = threading.Condition()
        self._latest: tuple[float, Observation] | None = None
        self._active = False  # the schedule of Sec. 4.5 still has work
        self._armed = False  # a plan was started (a rollback may re-open the schedule)
        self._base_revision = 0  # the head: the revision the next update builds on
        self._plan_revision = 0
        self._history: dict[int, Snapshot] = {}
        self._parent: dict[int, int] = {}  # revision -> its base revision
        self._fb_lock = threading.Lock()
        self._feedback: tuple[int, int] | None = None  # (accepted, seen) of the controller
        #: the wire with the injected update faults (update_reorder's held update)
        self.wire = UpdateWire(self._pub, self._faults, self.counters, next_revision,
                               lambda: self._plan_revision, self._note_handled)
        self._plan: Plan | None = None
        self._resend_from: int | None = None  # revision to re-send (controller restarted)
        self._resent_wall = -np.inf  # [s monotonic] of the last re-send
        self._stop = False
        self.sync = sync or SyncConfig()
        if self.sync.enabled and self.updater.config.dt_prime < HANDLE_LOOKAHEAD:
            raise ValueError(f"dt' = {self.updater.config.dt_prime} s is shorter than the "
                             f"controller's lookahead {HANDLE_LOOKAHEAD} s")
        self.launcher = ProgressGate()  # sync: the launcher's decisions
        #: sync: (stamp [s sim], valid, H_0^o, episode) of every estimate, oldest first
        self._queue: deque[tuple[float, bool, Observation, int]] = deque()
        self._taking: float | None = None  # [s sim] the estimate the sync worker takes
        self._sync_feedback = SyncFeedback()  # sync: the controller's feedback by sim time
        self._last_ack: tuple[int, int] | None = None  # sync: the newest (restarts)
        self._plan_stamp = -np.inf  # sync: [s sim] the estimate the armed plan was asked on
        self._plan_episode = 0
        self._episode = -1  # sync: of the newest estimate taken
        if self.sync.enabled:
            self.counters.update(sync_timeouts=0, sync_feedback_timeouts=0, progress_published=0)
        self._pub_progress = bus.publisher(topics.PLANNER_PROGRESS)
        self._sub = bus.subscribe(topics.OBJECT_POSE, self._on_pose)
        self._sub_ack = bus.subscribe(topics.REVISION_ACK, self._on_revision_ack)
        self._sub_launch = (bus.subscribe(topics.LAUNCH_PROGRESS, self._on_launch_progress)
                            if self.sync.enabled else None)
        self._thread = threading.Thread(target=self._run_sync if self.sync.enabled
                                        else self._run, daemon=True, name="online-update")
        self._thread.start()

    @property
    def faults(self) -> list[Fault]:
        """The injected planner faults (the wire's included)."""
        return self.wire.faults

    @faults.setter
    def faults(self, faults: list[Fault]) -> None:
        self.wire.faults = list(faults)

    @property
    def enabled(self) -> bool:
        """Whether the loop streams online updates (else: the offline plan only)."""
        return bool(self.counters["online_updates_enabled"])

    def set_enabled(self, enabled: bool) -> None:
        """Turn the online updates on or off (off: nothing is computed or published)."""
        with self._cv:
            self.counters["online_updates_enabled"] = int(bool(enabled))

    # ------------------------------------------------------------------ inputs
    def start(self, plan: Plan, transform_object_to_base: np.ndarray,
              stamp: float = -np.inf, episode: int = 0,
              velocity: np.ndarray | None = None) -> None:
        """Arm the schedule for a new plan made for H_0^o (replaces any previous);
        ``stamp`` [s sim] and ``episode``: of the estimate the request was decided on
        (sync: the loop handles the estimates of that episode after it); a moving object:
        H_0^o at the grasp time and its ``velocity`` [m/s]."""
        with self._cv:
            if self.sync.enabled:  # a re-plan: the estimates before s go to the old plan
                self._cv.wait_for(lambda: not self._older_pending(stamp), self.sync.timeout)
            self._plan_stamp, self._plan_episode = stamp, episode
            if self.sync.enabled:  # a new chain; the controller takes the plan at s + L
                self._sync_feedback.reset()
                self._sync_feedback.sent(plan.revision, stamp + HANDLE_LOOKAHEAD)
            self.updater.reset(plan, transform_object_to_base, velocity)
            self._plan, self._resend_from = plan, None
            self._base_revision = self._plan_revision = plan.revision
            self._history = {plan.revision: self._snapshot()}
            self._parent = {}
            self.wire.drop_held()
            with self._fb_lock:
                self._feedback = None
            self._latest = None
            self._active = self._armed = True

    def _on_pose(self, env: Envelope, msg: ObjectPoseEstimate) -> None:
        if self.sync.enabled:  # every estimate, valid or not: each one is progress
            with self._cv:
                self._queue.append((env.stamp, bool(env.valid),
                                    observation(msg, env.stamp, self.moving), msg.episode))
                self._cv.notify()
            return
        if not env.valid:
            return
        H = observation(msg, env.stamp, self.moving)
        with self._cv:
            if self._latest is not None:
                self.counters["estimates_skipped"] += 1
            self._latest = (env.stamp, H)
            self._cv.notify()

    def _on_launch_progress(self, _env: Envelope, msg: SyncProgress) -> None:
        self.launcher.advance(msg.episode, msg.stamp, msg.final)

    def _on_revision_ack(self, env: Envelope, ack: RevisionAck) -> None:
        accepted = -1 if ack.accepted is None else ack.accepted
        seen = -1 if ack.seen is None else ack.seen
        if self.sync.enabled:  # the worker picks the feedback of its estimate's time
            with self._fb_lock:
                before = self._last_ack
                self._last_ack = (accepted, seen)
                self.counters["revision_feedback"] += 1
            if ack.result != "report":  # reports go with the heartbeat: wall-clock times
                self._sync_feedback.add(env.stamp, accepted, seen, ack.handled)
        else:
            with self._fb_lock:
                before = self._feedback
                self._feedback = (accepted, seen)
                self.counters["revision_feedback"] += 1
        if before is not None and before[0] >= 0 and accepted < 0 and seen < 0:
            # a controller without any plan after one that had ours: it restarted
            with self._cv:
                if self._armed:
                    self._resend_from = before[0]
                    self._cv.notify()

    # ------------------------------------------------------------------ revisions
    def _snapshot(self) -> Snapshot:
        return Snapshot.of(self.updater)

    def _chain(self, head: int) -> list[int]:
        """head, its base, ... back to the plan revision (what the head builds on)."""
        out = [head]
        while out[-1] in self._parent:
            out.append(self._parent[out[-1]])
        return out

    def _resync(self) -> bool:
        """Roll back to the controller's accepted revision when the own chain broke
        (module docstring); True when it did."""
        with self._fb_lock:
            fb = self._feedback
        if fb is None:
            return False
        accepted, seen = fb
        head = self._base_revision
        if accepted == head or accepted not in self._history:
            return False
        chain = self._chain(head)
        broken = accepted not in chain or any(accepted < x <= seen for x in chain)
        if not broken:
            return False  # the controller has not handled the newest ones yet
        self._history[accepted].restore(self.updater)
        self._base_revision = accepted
        self.wire.drop_held()  # built on the abandoned chain
        self.counters["updates_rebased"] += 1
        log.info("online loop rebased on the controller's revision %d (head was %d)",
                 accepted, head)
        return True

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (self._latest is None or not self._armed):
                    self._cv.wait(0.5)
                if self._stop:
                    return
                t_act, H = self._latest
                self._latest = None
                if not self.enabled:  # the offline plan only: nothing to compute
                    self.counters["estimates_ignored_offline"] += 1
                    continue
                try:
                    if self._resend_from is not None:
                        self._resend(t_act)
                    if self._resync():
                        self._active = True  # e.g. a rejected swing update is redone
                    if self._active:
                        self._step(t_act, H)
                    self.wire.release_held(t_act)
                except Exception:  # the loop must survive a bug in one update
                    log.exception("online update raised")

    # ------------------------------------------------------------------ sync worker
    def _run_sync(self) -> None:
        """The deterministic lockstep's loop: every estimate in order, then the progress
        (module docstring)."""
        while True:
            with self._cv:
                while not self._stop and not self._queue:
                    self._cv.wait(0.5)
                if self._stop:
                    return
                stamp, valid, H, episode = self._queue.popleft()
                self._taking = stamp
            try:
                self._take_in_order(stamp, valid, H, episode)
            except Exception:  # the loop must survive a bug in one update
                log.exception("online update raised")
            with self._cv:
                self._taking = None
                self._cv.notify_all()
            self._pub_progress.put(SyncProgress(service="planner", episode=episode,
                                                stamp=stamp), stamp=stamp)
            self.counters["progress_published"] += 1

    def _older_pending(self, stamp: float) -> bool:
        """An estimate older than ``stamp`` [s sim] is queued or being taken (sync)."""
        return ((self._taking is not None and self._taking < stamp)
                or any(item[0] < stamp for item in self._queue))

    def _take_in_order(self, stamp: float, valid: bool, H: Observation, episode: int) -> None:
        """One estimate of the deterministic lockstep, after its gates."""
        timeout = self.sync.timeout
        if after_first_reset(episode) and not self.launcher.wait(episode, stamp, timeout):
            self.counters["sync_timeouts"] += 1
            log.warning("online loop: no launcher progress to %.3f s within %.0f s",
                        stamp, timeout)
        with self._cv:
            if not (valid and self._armed and episode == self._plan_episode
                    and stamp > self._plan_stamp + 1e-9):
                return
        feedback, complete = self._sync_feedback.at(stamp, timeout)
        if not complete:
            self.counters["sync_feedback_timeouts"] += 1
        with self._cv:
            with self._fb_lock:
                self._feedback = feedback
            if not self.enabled:  # the offline plan only: nothing to compute
                self.counters["estimates_ignored_offline"] += 1
                return
            if self._resend_from is not None:
                self._resend(stamp)
            if self._resync():
                self._active = True
            if self._active:
                self._step(stamp, H)
            self.wire.release_held(stamp)

    def _step(self, t_act: float, obs: Observation) -> None:
        """One pass of the schedule of Sec. 4.5 (called with the lock held)."""
        up = self.updater
        if up.approach_open(t_act):
            H, v = aim(obs, up.segments["approach"].t_end)
            dp, dr = pose_change(H, up.pose_approach)
            if dp < self.min_change[0] and dr < self.min_change[1]:
                return
            if self._injected_failure(t_act):
                return
            out = up.update_approach(H, t_act, velocity=v)
        elif up.grasp_pending:
            if self._injected_failure(t_act):
                return
            out = up.update_grasp_retreat(t_act)
            if not out.ok and out.failure == "horizon":
                self._active = False
        elif self.moving and up.config.swing_updates and not swing_over(up, t_act):
            out = (swing_update_for(up, *aim(obs, up.segments["approach"].t_end), t_act,
                                    self.min_change) if swing_open(up, t_act) else None)
            if out is None or self._injected_failure(t_act):
                return
        else:
            self._active = False
            return
        if not out.ok:
            self.counters[f"updates_failed_{out.failure}"] += 1
            log.info("online update (%s) failed: %s", out.kind, out.reason)
            return
        if out.regrasped:
            swing = self._swing_after_regrasp(out, t_act)
            if swing is not None:
                self._publish(swing, t_act, approach=out)
            return
        self._publish(out, t_act)

    def _swing_after_regrasp(self, out: UpdateOutcome, t_act: float) -> UpdateOutcome | None:
        """Segments 2 and 3 for an approach whose grasp angle was re-selected, computed
        on top of it: the whole new reference goes out as ONE update, so that the
        controller takes or refuses both together (alone, such an approach ends where
        the old swing does not start). None when the swing fails: nothing is published
        (``updates_failed_regrasp_swing``)."""
        before = self._snapshot()
        self.updater.commit(out)
        swing = self.updater.update_grasp_retreat(t_act)
        before.restore(self.updater)
        if not swing.ok:
            self.counters["updates_failed_regrasp_swing"] += 1
            log.info("grasp angle re-selected to %.2f deg, but segments 2, 3 failed (%s): "
                     "the update is dropped", np.degrees(out.phi_g), swing.reason)
            return None
        return swing

    def _publish(self, out: UpdateOutcome, t_act: float,
                 approach: UpdateOutcome | None = None) -> bool:
        """Send one successful update on the current head, adopt, count and record it;
        False when refused before sending (non-finite). ``approach``: the re-selected
        approach ``out`` (its swing) was computed on, adopted first, valid from its time."""
        up = self.updater
        if not all(np.all(np.isfinite(s.spline.control_points)) for s in out.segments.values()):
            self.counters["updates_failed_verify"] += 1
            return False
        rev = self.next_revision()
        msg = up.message(out, self._base_revision, rev)
        self.counters["wire_offsets_refused"] = up.wire_offsets_refused
        if approach is not None:
            wall = (approach.timings_ms.get("update", 0.0) + out.timings_ms.get("update", 0.0))
            msg = msg.model_copy(update={
                "valid_from": float(min(approach.valid_from, out.valid_from)),
                "compute_wall_ms": float(wall)})
            up.commit(approach)
        self.wire.emit(msg, t_act)
        up.commit(out)
        self._parent[rev] = self._base_revision
        self._history[rev] = self._snapshot()
        for old in sorted(self._history)[:-HISTORY]:
            if old != self._plan_revision:
                self._history.pop(old)
        self._base_revision = rev
        self.counters["updates_published"] += 1
        if approach is not None:
            self.counters["updates_regrasped"] += 1
            log.info("online update rev %d: grasp angle re-selected, phi_g = %.2f deg (%s)",
                     rev, np.degrees(approach.phi_g), approach.ik_reason)
        ms = out.timings_ms.get("update", 0.0) + (
            0.0 if approach is None else approach.timings_ms.get("update", 0.0))
        self.last_update_ms.append(ms)
        self.counters["update_ms_max"] = max(self.counters["update_ms_max"], int(ms))
        record_update(self.recorder, out, msg.revision, t_act)
        return True

    def _resend(self, t_act: float, min_period: float = 1.0) -> None:
        """The controller restarted without a plan: send it the reference it last
        accepted as a new plan revision, joined when the arm is still near it
        (services.controller.acceptance); at most once per ``min_period`` [s wall]."""
        rev_old, self._resend_from = self._resend_from, None
        if self.publish_plan is None or self._plan is None:
            return
        if time.monotonic() - self._resent_wall < min_period:
            return
        snap = self._history.get(rev_old, self._snapshot())
        if max(st.t_start + st.duration for st in snap.segments.values()) <= t_act:
            return  # the plan is over: nothing to resume
        rev = self.next_revision()
        plan = self._plan.model_copy(update={
            "revision": rev, "request_id": f"{self._plan.request_id}-resume",
            "segments": [st.to_message() for st in self.updater.continuous(snap.segments)]})
        snap.restore(self.updater)
        self._history[rev] = snap
        self._parent[rev] = rev_old
        self._base_revision = rev
        self.wire.drop_held()
        self._resent_wall = time.monotonic()
        self._note_handled(rev, t_act)
        self.counters["plans_resent"] += 1  # before the send: a reader sees both together
        self.publish_plan(plan, t_act)
        log.warning("controller restarted: re-sent revision %d as plan %d", rev_old, rev)

    def _injected_failure(self, t_act: float) -> bool:
        """``update_fail``: this update counts as failed (as if IK/QP had failed)."""
        if active(self.faults, "update_fail", t_act) is None:
            return False
        self.counters["updates_failed_fault"] += 1
        return True

    def _note_handled(self, revision: int, stamp: float) -> None:
        """sync: the controller takes ``revision``, sent stamped ``stamp``, then."""
        if self.sync.enabled:
            self._sync_feedback.sent(revision, stamp + HANDLE_LOOKAHEAD)

    def stop(self) -> None:
        """Disarm the schedule (a move without a grasp replaced the plan)."""
        with self._cv:
            self._active = self._armed = False
            self._latest = None
            self.wire.drop_held()

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._active = self._armed = False
            self._cv.notify()
        self._thread.join(timeout=2.0)
