"""The estimator node: :class:`ObjectPoseFilter` on the Zenoh bus.

Inputs: ``JOINT_STATE`` (prediction at the joint-state rate) and ``CAMERA_POSE``
(measurement updates at the image's exposure stamp; ``"no_detection"`` only ages the
estimate). Output: ``OBJECT_POSE`` at ``publish_rate`` in sim time (on the joint-state
grid), with the envelope ``valid`` flag; before the first measurement a placeholder
(identity pose, covariance ``1e6 E``, age = time since the first joint state) goes out
with ``valid=False`` so that consumers see the stream is alive; after a ``"rough"``
measurement (issue 14) that placeholder is the rough pose instead, flagged ``rough``
(``services.estimator.rough``), still ``valid=False``. Each estimate carries
``measurement_stamp``, the image stamp of the newest measurement the filter used; with
the constant-velocity model (``FilterConfig.motion_model``, issue 17) also the object's
``linear_velocity``, ``angular_velocity`` and their 12x12 ``motion_covariance``.
While the node runs, a heartbeat on ``STATUS/estimator`` carries the counters. The
sim's truth topic is never subscribed.

Zenoh callbacks run on Zenoh threads; one lock serialises them around the filter.
Malformed messages are counted by the bus (decode errors, in the heartbeat per topic
and reason: ``joint_state_decode_errors_<reason>``, ``camera_pose_decode_errors_<reason>``);
input the filter refuses (:class:`EstimatorError`) is counted here; neither stops the
node. False detections are rejected by the filter's innovation gates (chi-square and
distance, :mod:`services.estimator.ekf`), counted as ``measurements_gated``
(``measurements_gated_chi2``, ``measurements_gated_distance``).

Deterministic lockstep (``NodeConfig.sync``, issue 19, :mod:`common.sync`): the joint
states are processed in order on a worker thread, and the measurement of camera frame
i enters the filter at the first joint state at or after its due time (the frame's
release, known from the joint states' ``frames_released`` count, plus
:data:`common.sync.VISION_LATENCY`), never when it happens to arrive. Before it goes
to a joint state the worker waits until every measurement due by then has arrived
(after the first reset only; at most ``sync.timeout`` [s wall]: then it goes on without
them, counted as ``sync_timeouts`` and ``sync_frames_missed``; a measurement that comes
after that is ``sync_measurements_late`` and dropped).

Rerun (``recorder``): the estimated pose ``world/object_estimate`` (with the object's
boxes) and the covariance traces ``plots/estimator/cov_trace_position_m2`` /
``cov_trace_rotation_rad2`` at ``NodeConfig.record_rate``; per measurement its gate
decision ``plots/estimator/gate`` (1 accepted, 0 rejected by a gate, -1 stale,
2 (re)initialised), the squared Mahalanobis distance and the innovation [mm, deg].
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import rerun as rr

from common.bus import BusLike
from common.convert import matrix_from_pose, pose_from_matrix
from common.node import Heartbeat, WaitingNode, subscription_counters
from common.recording import Recorder
from common.sync import FrameSchedule, SyncConfig, after_first_reset
from models import grasp_object
from schemas import topics
from schemas.envelope import Envelope
from schemas.perception import CameraPoseMeasurement, ObjectPoseEstimate
from schemas.robot import JointState
from schemas.system import Status
from services.estimator.ekf import EstimatorError, ObjectPoseFilter, Outcome
from services.estimator.rough import ROUGH_COVARIANCE, rough_pose

log = logging.getLogger(__name__)

SERVICE = "estimator"
_PLACEHOLDER_COVARIANCE = (1e6 * np.eye(6)).tolist()
#: gate decision per outcome on the ``plots/estimator/gate`` timeline
GATE_CODES = {Outcome.ACCEPTED: 1.0, Outcome.GATED: 0.0, Outcome.STALE: -1.0,
              Outcome.INITIALISED: 2.0, Outcome.REINITIALISED: 2.0}


@dataclass
class NodeConfig:
    """Timing of the node."""

    publish_rate: float = 100.0  # [Hz sim time] OBJECT_POSE
    status_period: float = 0.5  # [s wall] heartbeat
    record_rate: float = 20.0  # [Hz sim time] estimate into the Rerun recording
    sync: SyncConfig = field(default_factory=SyncConfig)  # deterministic lockstep (issue 19)

    def __post_init__(self) -> None:
        if not self.publish_rate > 0:
            raise EstimatorError(f"publish_rate must be > 0, got {self.publish_rate}")


class EstimatorNode(WaitingNode):
    """Feeds the filter from the bus and publishes its estimate."""

    def __init__(self, bus: BusLike, filt: ObjectPoseFilter | None = None,
                 config: NodeConfig | None = None, recorder: Recorder | None = None) -> None:
        super().__init__()
        self.bus = bus
        self.filter = filt or ObjectPoseFilter()
        self.config = config or NodeConfig()
        self.rec = recorder or Recorder(SERVICE, None, "")
        self._record_period = 1.0 / self.config.record_rate if self.config.record_rate > 0 \
            else float("inf")
        self._next_record = -float("inf")
        if self.rec.enabled:
            parts = grasp_object.BOX_PARTS
            self.rec.log("world/object_estimate/shape", rr.Boxes3D(
                half_sizes=[p.half_extents for p in parts], centers=[p.centre for p in parts],
                colors=[(60, 140, 255)] * len(parts)), static=True)
        self._lock = threading.Lock()
        self._period = 1.0 / self.config.publish_rate
        self._next_publish: float | None = None
        self._first_stamp: float | None = None
        self._last_stamp: float | None = None
        self.counters = {"published": 0, "published_valid": 0, "no_detection": 0,
                         "joint_states_rejected": 0, "measurements_rejected": 0,
                         "episodes": 0, "measurements_from_old_episode": 0,
                         "rough_measurements": 0, "rough_rejected": 0, "published_rough": 0}
        self._episode = 0  # the sim's episode of the newest joint state
        #: (image stamp [s], H_0^o) of the newest rough pose while the filter has none
        self._rough: tuple[float, np.ndarray] | None = None
        self._pub = bus.publisher(topics.OBJECT_POSE)
        self.heartbeat = Heartbeat(bus, SERVICE, self.status, lambda: self.filter.time or 0.0,
                                   self.config.status_period)
        self._sync = self.config.sync.enabled
        if self._sync:
            self.counters.update(sync_timeouts=0, sync_frames_missed=0,
                                 sync_measurements_late=0, sync_wait_us=0)
        self._cv = threading.Condition()  # sync: the inbox and the measurements by frame
        self._inbox: deque[tuple[Envelope, JointState]] = deque()
        self._frames: dict[tuple[int, int], CameraPoseMeasurement] = {}
        self._schedule = FrameSchedule()
        self._taken = 0  # sync: frames of the episode whose measurement was taken
        self._processed: tuple[int, float] = (-1, -float("inf"))  # sync: (episode, stamp)
        self._stopping = threading.Event()
        self._worker: threading.Thread | None = None
        if self._sync:
            self._worker = threading.Thread(target=self._run_sync, daemon=True,
                                            name="estimator sync")
            self._worker.start()
        self._sub_state = bus.subscribe(topics.JOINT_STATE, self._on_joint_state)
        self._sub_pose = bus.subscribe(topics.CAMERA_POSE, self._on_camera_pose)

    # ------------------------------------------------------------ callbacks
    def _on_joint_state(self, env: Envelope, msg: JointState) -> None:
        if self._sync:
            with self._cv:
                self._inbox.append((env, msg))
                self._cv.notify_all()
            return
        with self._lock:
            if self._predict(env, msg):
                self._maybe_publish(env.stamp)

    def _predict(self, env: Envelope, msg: JointState) -> bool:
        """The filter's prediction to the joint state's stamp (a new episode when sim time
        ran backwards); False when the filter refused it. Called with the lock held."""
        if self._last_stamp is not None and env.stamp < self._last_stamp - 1e-9:
            # sim time ran backwards: a new episode; forget the old object
            self.filter.reset()
            self._rough = None
            self._first_stamp = self._next_publish = None
            self._next_record = -float("inf")
            self.counters["episodes"] += 1
        self._last_stamp = env.stamp
        self._episode = msg.episode
        try:
            self.filter.on_joint_state(env.stamp, msg.q, msg.qd)
        except EstimatorError as exc:
            self.counters["joint_states_rejected"] += 1
            log.debug("joint state refused: %s", exc)
            return False
        if self._first_stamp is None:
            self._first_stamp = env.stamp
            self._next_publish = env.stamp
        return True

    def _maybe_publish(self, stamp: float) -> None:
        """The estimate at ``stamp`` [s sim] when it is on the publication grid."""
        assert self._next_publish is not None
        if stamp + 1e-9 >= self._next_publish:
            self._publish(stamp)
            # next tick on the grid; skip ticks that a gap in the stream jumped over
            n = max(1, int(np.floor((stamp - self._next_publish) / self._period)) + 1)
            self._next_publish += n * self._period

    # ------------------------------------------------------------ deterministic lockstep
    def _run_sync(self) -> None:
        """Take the joint states in order; each one after the measurements due by it."""
        while not self._stopping.is_set():
            with self._cv:
                self._cv.wait_for(lambda: bool(self._inbox) or self._stopping.is_set(),
                                  timeout=0.5)
                if not self._inbox:
                    continue
                env, msg = self._inbox.popleft()
            if (msg.episode, env.stamp) <= self._processed:
                continue  # a state the sim sent again
            self._processed = (msg.episode, env.stamp)
            try:
                due = self._due_measurements(env, msg)
                with self._lock:
                    if not self._predict(env, msg):
                        continue
                    for m in due:
                        self._apply(m)
                    self._maybe_publish(env.stamp)
            except Exception:  # one bad step must not end the worker
                log.exception("estimator: a synchronised step failed")

    def _due_measurements(self, env: Envelope, msg: JointState) -> list[CameraPoseMeasurement]:
        """The measurements due by this joint state, in frame order, after waiting for
        the ones not there yet (module docstring)."""
        timeout = self.config.sync.timeout
        with self._cv:
            if msg.episode != self._schedule.episode:
                self._taken = 0
                self._frames = {k: m for k, m in self._frames.items() if k[0] >= msg.episode}
            self._schedule.on_joint_state(msg.episode, env.stamp, msg.frames_released)
            n_due = self._schedule.due_by(env.stamp)
            wanted = [(msg.episode, i) for i in range(self._taken + 1, n_due + 1)]
            # before the first reset nothing is waited for; a newer episode in the inbox
            # ends a wait
            if after_first_reset(msg.episode) and not all(k in self._frames for k in wanted):
                t0 = time.monotonic()
                ok = self._cv.wait_for(
                    lambda: all(k in self._frames for k in wanted) or self._stopping.is_set()
                    or (bool(self._inbox) and self._inbox[-1][1].episode > msg.episode),
                    timeout=timeout)
                self.counters["sync_wait_us"] += int((time.monotonic() - t0) * 1e6)
                if not ok:
                    self.counters["sync_timeouts"] += 1
                    missed = sum(k not in self._frames for k in wanted)
                    self.counters["sync_frames_missed"] += missed
                    log.warning("estimator: %d measurement(s) due by %.3f s did not come "
                                "within %.0f s", missed, env.stamp, timeout)
            self._taken = max(self._taken, n_due)
            return [self._frames.pop(k) for k in wanted if k in self._frames]

    def _on_camera_pose(self, _env: Envelope, msg: CameraPoseMeasurement) -> None:
        if self._sync and msg.frame_index > 0:
            with self._cv:
                if msg.episode < self._schedule.episode or (
                        msg.episode == self._schedule.episode
                        and msg.frame_index <= self._taken):
                    self.counters["sync_measurements_late"] += 1
                    return
                self._frames[(msg.episode, msg.frame_index)] = msg
                self._cv.notify_all()
            return
        with self._lock:
            self._apply(msg)

    def _apply(self, msg: CameraPoseMeasurement) -> None:
        """One measurement into the filter (or the rough pose). Called with the lock held."""
        if msg.status == "rough" and msg.pose_obj_in_cam is not None:
            self._on_rough(msg)
            return
        if msg.status != "ok" or msg.pose_obj_in_cam is None:
            self.counters["no_detection"] += 1
            return
        if self._last_stamp is not None and msg.image_stamp > self._last_stamp + 0.1:
            # images are exposed before the state stream passes them: a stamp ahead
            # of it comes from an episode before the last reset
            self.counters["measurements_from_old_episode"] += 1
            return
        try:
            outcome = self.filter.on_measurement(msg.image_stamp,
                                                 matrix_from_pose(msg.pose_obj_in_cam))
        except EstimatorError as exc:
            self.counters["measurements_rejected"] += 1
            log.debug("measurement refused: %s", exc)
            return
        log.debug("measurement at %.3f: %s", msg.image_stamp, outcome)
        if self.rec.enabled and outcome in GATE_CODES:
            self._record_gate(msg.image_stamp, outcome)

    def _on_rough(self, msg: CameraPoseMeasurement) -> None:
        """Keep the rough pose of a ``"rough"`` measurement while the filter has no
        estimate (``services.estimator.rough``); it never enters the filter."""
        self.counters["rough_measurements"] += 1
        if self.filter.initialised:
            return
        H0c = self.filter.camera_pose_at(msg.image_stamp)
        if H0c is None:
            self.counters["rough_rejected"] += 1
            return
        candidates = [matrix_from_pose(p) for p in (msg.pose_obj_in_cam, *msg.alternatives)]
        H = rough_pose(candidates, H0c)
        if H is None:
            self.counters["rough_rejected"] += 1
            return
        self._rough = (msg.image_stamp, H)

    # ------------------------------------------------------------ outputs
    def _publish(self, stamp: float) -> None:
        est = self.filter.estimate(stamp)
        if est is None and self._rough is not None:
            t_rough, H_rough = self._rough
            msg = ObjectPoseEstimate(pose_obj_in_base=pose_from_matrix(H_rough),
                                     covariance=ROUGH_COVARIANCE,
                                     age_of_last_measurement=max(stamp - t_rough, 0.0),
                                     measurement_stamp=t_rough, rough=True,
                                     episode=self._episode)
            self._pub.put(msg, stamp=stamp, valid=False)
            self.counters["published"] += 1
            self.counters["published_rough"] += 1
            return
        if est is None:
            assert self._first_stamp is not None
            msg = ObjectPoseEstimate(pose_obj_in_base=pose_from_matrix(np.eye(4)),
                                     covariance=_PLACEHOLDER_COVARIANCE,
                                     age_of_last_measurement=stamp - self._first_stamp,
                                     episode=self._episode)
            valid = False
        else:
            pose = pose_from_matrix(est.transform_object_to_base)
            motion = {}  # the constant-velocity model's twist (issue 17); still: none
            if est.motion_covariance is not None:
                motion = {"linear_velocity": est.linear_velocity,
                          "angular_velocity": est.angular_velocity,
                          "motion_covariance": est.motion_covariance[:12, :12]}
                if est.turn_rate is not None:  # constant turn: its row of the 13x13
                    motion |= {"turn_rate": est.turn_rate,
                               "turn_covariance": est.motion_covariance[12].tolist()}
            msg = ObjectPoseEstimate(pose_obj_in_base=pose, covariance=est.covariance,
                                     age_of_last_measurement=est.age,
                                     measurement_stamp=est.measurement_stamp,
                                     episode=self._episode, **motion)
            valid = est.valid
        self._pub.put(msg, stamp=stamp, valid=valid)
        self.counters["published"] += 1
        self.counters["published_valid"] += int(valid)
        if est is not None and self.rec.enabled and stamp + 1e-9 >= self._next_record:
            self._next_record = stamp + self._record_period
            self._record_estimate(stamp, est.transform_object_to_base, est.covariance, valid)

    # ------------------------------------------------------------ recording
    def _record_estimate(self, stamp: float, H: np.ndarray, cov: np.ndarray,
                         valid: bool) -> None:
        """Estimated pose H_0^o and covariance traces at ``stamp`` [s]."""
        rec = self.rec
        rec.time(stamp)
        rec.transform("world/object_estimate", H)
        rec.scalars("plots/estimator/cov_trace_position_m2", float(np.trace(cov[:3, :3])))
        rec.scalars("plots/estimator/cov_trace_rotation_rad2", float(np.trace(cov[3:, 3:])))
        rec.scalars("plots/estimator/valid", float(valid))

    def _record_gate(self, stamp: float, outcome: Outcome) -> None:
        """The gate decision on one measurement, at its exposure stamp [s]."""
        rec = self.rec
        rec.time(stamp)
        rec.scalars("plots/estimator/gate", GATE_CODES[outcome])
        if outcome in (Outcome.ACCEPTED, Outcome.GATED, Outcome.REINITIALISED):
            if self.filter.last_mahalanobis2 is not None:
                rec.scalars("plots/estimator/mahalanobis2", self.filter.last_mahalanobis2)
            if self.filter.last_innovation is not None:
                moved, turned = self.filter.last_innovation
                rec.scalars("plots/estimator/innovation_mm", 1e3 * moved)
                rec.scalars("plots/estimator/innovation_deg", float(np.degrees(turned)))

    def status(self) -> Status:
        """The heartbeat: filter counters, node counters and bus decode errors."""
        with self._lock:
            counters = {**self.filter.counters, **self.counters}
            est = self.filter.estimate()
        for name, sub in (("joint_state", self._sub_state), ("camera_pose", self._sub_pose)):
            counters.update(subscription_counters(sub.counters, f"{name}_"))
        if est is None:
            state, message = "starting", "waiting for the first measurement"
        elif est.valid:
            state, message = "ok", ""
        else:
            state, message = "degraded", f"last measurement {est.age:.3f} s old"
        return Status(service=SERVICE, state=state, message=message, counters=counters)

    # ------------------------------------------------------------ run
    def run(self) -> None:
        """Heartbeat until :meth:`stop` (the callbacks do the work)."""
        self.heartbeat.start()
        super().run()

    def close(self) -> None:
        """End the heartbeat (and the sync worker), send the last heartbeat."""
        self.stop()
        self._stopping.set()
        with self._cv:
            self._cv.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
        self.heartbeat.stop()
        self.heartbeat.publish()
