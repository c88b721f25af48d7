"""The estimator node: :class:`ObjectPoseFilter` on the Zenoh bus.

Inputs: ``JOINT_STATE`` (prediction at the joint-state rate) and ``CAMERA_POSE``
(measurement updates at the image's exposure stamp; ``"no_detection"`` only ages the
estimate). Output: ``OBJECT_POSE`` at ``publish_rate`` in sim time (on the joint-state
grid), with the envelope ``valid`` flag; before the first measurement a placeholder
(identity pose, covariance ``1e6 E``, age = time since the first joint state) goes out
with ``valid=False`` so that consumers see the stream is alive; after a ``"rough"``
measurement (issue 14) that placeholder is the rough pose instead, flagged ``rough``
(``services.estimator.rough``), still ``valid=False``. Each estimate carries
``measurement_stamp``, the image stamp of the newest measurement the filter used.
While the node runs, a heartbeat on ``STATUS/estimator`` carries the counters. The
sim's truth topic is never subscribed.

Zenoh callbacks run on Zenoh threads; one lock serialises them around the filter.
Malformed messages are counted by the bus (decode errors, in the heartbeat per topic
and reason: ``joint_state_decode_errors_<reason>``, ``camera_pose_decode_errors_<reason>``);
input the filter refuses (:class:`EstimatorError`) is counted here; neither stops the
node. False detections are rejected by the filter's innovation gates (chi-square and
distance, :mod:`services.estimator.ekf`), counted as ``measurements_gated``
(``measurements_gated_chi2``, ``measurements_gated_distance``).

Rerun (``recorder``): the estimated pose ``world/object_estimate`` (with the object's
boxes) and the covariance traces ``plots/estimator/cov_trace_position_m2`` /
``cov_trace_rotation_rad2`` at ``NodeConfig.record_rate``; per measurement its gate
decision ``plots/estimator/gate`` (1 accepted, 0 rejected by a gate, -1 stale,
2 (re)initialised), the squared Mahalanobis distance and the innovation [mm, deg].
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
import rerun as rr

from common.bus import BusLike
from common.convert import matrix_from_pose, pose_from_matrix
from common.node import Heartbeat, WaitingNode, subscription_counters
from common.recording import Recorder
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
        #: (image stamp [s], H_0^o) of the newest rough pose while the filter has none
        self._rough: tuple[float, np.ndarray] | None = None
        self._pub = bus.publisher(topics.OBJECT_POSE)
        self.heartbeat = Heartbeat(bus, SERVICE, self.status, lambda: self.filter.time or 0.0,
                                   self.config.status_period)
        self._sub_state = bus.subscribe(topics.JOINT_STATE, self._on_joint_state)
        self._sub_pose = bus.subscribe(topics.CAMERA_POSE, self._on_camera_pose)

    # ------------------------------------------------------------ callbacks
    def _on_joint_state(self, env: Envelope, msg: JointState) -> None:
        with self._lock:
            if self._last_stamp is not None and env.stamp < self._last_stamp - 1e-9:
                # sim time ran backwards: a new episode; forget the old object
                self.filter.reset()
                self._rough = None
                self._first_stamp = self._next_publish = None
                self._next_record = -float("inf")
                self.counters["episodes"] += 1
            self._last_stamp = env.stamp
            try:
                self.filter.on_joint_state(env.stamp, msg.q, msg.qd)
            except EstimatorError as exc:
                self.counters["joint_states_rejected"] += 1
                log.debug("joint state refused: %s", exc)
                return
            if self._first_stamp is None:
                self._first_stamp = env.stamp
                self._next_publish = env.stamp
            assert self._next_publish is not None
            if env.stamp + 1e-9 >= self._next_publish:
                self._publish(env.stamp)
                # next tick on the grid; skip ticks that a gap in the stream jumped over
                n = max(1, int(np.floor((env.stamp - self._next_publish) / self._period)) + 1)
                self._next_publish += n * self._period

    def _on_camera_pose(self, _env: Envelope, msg: CameraPoseMeasurement) -> None:
        with self._lock:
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
                                     measurement_stamp=t_rough, rough=True)
            self._pub.put(msg, stamp=stamp, valid=False)
            self.counters["published"] += 1
            self.counters["published_rough"] += 1
            return
        if est is None:
            assert self._first_stamp is not None
            msg = ObjectPoseEstimate(pose_obj_in_base=pose_from_matrix(np.eye(4)),
                                     covariance=_PLACEHOLDER_COVARIANCE,
                                     age_of_last_measurement=stamp - self._first_stamp)
            valid = False
        else:
            pose = pose_from_matrix(est.transform_object_to_base)
            msg = ObjectPoseEstimate(pose_obj_in_base=pose, covariance=est.covariance,
                                     age_of_last_measurement=est.age,
                                     measurement_stamp=est.measurement_stamp)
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
        """End the heartbeat, send the last one."""
        self.stop()
        self.heartbeat.stop()
        self.heartbeat.publish()
