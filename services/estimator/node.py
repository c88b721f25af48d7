"""The estimator node: :class:`ObjectPoseFilter` on the Zenoh bus.

Inputs: ``JOINT_STATE`` (prediction at the joint-state rate) and ``CAMERA_POSE``
(measurement updates at the image's exposure stamp; ``"no_detection"`` only ages the
estimate). Output: ``OBJECT_POSE`` at ``publish_rate`` in sim time (on the joint-state
grid), with the envelope ``valid`` flag; before the first measurement a placeholder
(identity pose, covariance ``1e6 E``, age = time since the first joint state) goes out
with ``valid=False`` so that consumers see the stream is alive. A heartbeat on
``STATUS/estimator`` carries the counters. The sim's truth topic is never subscribed.

Zenoh callbacks run on Zenoh threads; one lock serialises them around the filter.
Malformed messages are counted by the bus (decode errors); input the filter refuses
(:class:`EstimatorError`) is counted here; neither stops the node.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.bus import Bus
from common.convert import matrix_from_pose, pose_from_matrix
from schemas import topics
from schemas.envelope import Envelope
from schemas.perception import CameraPoseMeasurement, ObjectPoseEstimate
from schemas.robot import JointState
from schemas.system import Status
from services.estimator.ekf import EstimatorError, ObjectPoseFilter

log = logging.getLogger(__name__)

SERVICE = "estimator"
_PLACEHOLDER_COVARIANCE = (1e6 * np.eye(6)).tolist()


@dataclass
class NodeConfig:
    """Timing of the node."""

    publish_rate: float = 100.0  # [Hz sim time] OBJECT_POSE
    status_period: float = 0.5  # [s wall] heartbeat

    def __post_init__(self) -> None:
        if not self.publish_rate > 0:
            raise EstimatorError(f"publish_rate must be > 0, got {self.publish_rate}")


class EstimatorNode:
    """Feeds the filter from the bus and publishes its estimate."""

    def __init__(self, bus: Bus, filt: ObjectPoseFilter | None = None,
                 config: NodeConfig | None = None) -> None:
        self.bus = bus
        self.filter = filt or ObjectPoseFilter()
        self.config = config or NodeConfig()
        self._lock = threading.Lock()
        self._period = 1.0 / self.config.publish_rate
        self._next_publish: float | None = None
        self._first_stamp: float | None = None
        self._last_stamp: float | None = None
        self._stop = threading.Event()
        self._last_status = 0.0
        self.counters = {"published": 0, "published_valid": 0, "no_detection": 0,
                         "joint_states_rejected": 0, "measurements_rejected": 0,
                         "episodes": 0, "measurements_from_old_episode": 0}
        self._pub = bus.publisher(topics.OBJECT_POSE)
        self._pub_status = bus.publisher(topics.STATUS.resolve(service=SERVICE))
        self._sub_state = bus.subscribe(topics.JOINT_STATE, self._on_joint_state)
        self._sub_pose = bus.subscribe(topics.CAMERA_POSE, self._on_camera_pose)

    # ------------------------------------------------------------ callbacks
    def _on_joint_state(self, env: Envelope, msg: JointState) -> None:
        with self._lock:
            if self._last_stamp is not None and env.stamp < self._last_stamp - 1e-9:
                # sim time ran backwards: a new episode; forget the old object
                self.filter.reset()
                self._first_stamp = self._next_publish = None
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

    # ------------------------------------------------------------ outputs
    def _publish(self, stamp: float) -> None:
        est = self.filter.estimate(stamp)
        if est is None:
            assert self._first_stamp is not None
            msg = ObjectPoseEstimate(pose_obj_in_base=pose_from_matrix(np.eye(4)),
                                     covariance=_PLACEHOLDER_COVARIANCE,
                                     age_of_last_measurement=stamp - self._first_stamp)
            valid = False
        else:
            pose = pose_from_matrix(est.transform_object_to_base)
            msg = ObjectPoseEstimate(pose_obj_in_base=pose, covariance=est.covariance,
                                     age_of_last_measurement=est.age)
            valid = est.valid
        self._pub.put(msg, stamp=stamp, valid=valid)
        self.counters["published"] += 1
        self.counters["published_valid"] += int(valid)

    def status(self) -> Status:
        """The heartbeat: filter counters, node counters and bus decode errors."""
        with self._lock:
            counters = {**self.filter.counters, **self.counters}
            est = self.filter.estimate()
        for name, sub in (("joint_state", self._sub_state), ("camera_pose", self._sub_pose)):
            c = sub.counters
            counters[f"{name}_received"] = c.received
            counters[f"{name}_decode_errors"] = c.decode_errors
            counters[f"{name}_gaps"] = c.gaps
            counters[f"{name}_callback_errors"] = c.callback_errors
        if est is None:
            state, message = "starting", "waiting for the first measurement"
        elif est.valid:
            state, message = "ok", ""
        else:
            state, message = "degraded", f"last measurement {est.age:.3f} s old"
        return Status(service=SERVICE, state=state, message=message, counters=counters)

    def publish_status(self, force: bool = False) -> None:
        """Publish the heartbeat if ``status_period`` [s wall] has passed (or ``force``)."""
        now = time.monotonic()
        if not force and now - self._last_status < self.config.status_period:
            return
        self._last_status = now
        self._pub_status.put(self.status(), stamp=self.filter.time or 0.0)

    # ------------------------------------------------------------ run
    def run(self, max_wall: float | None = None) -> None:
        """Heartbeat loop until :meth:`stop` (callbacks do the work)."""
        start = time.monotonic()
        while not self._stop.is_set():
            self.publish_status()
            if max_wall is not None and time.monotonic() - start >= max_wall:
                break
            self._stop.wait(min(0.05, self.config.status_period))
        self.publish_status(force=True)

    def stop(self) -> None:
        """Ask :meth:`run` to return."""
        self._stop.set()
