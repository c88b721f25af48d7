"""The vision node: camera images in, object pose measurements out (Sec. 3.1, (3.6)).

Thin I/O around :class:`services.vision.detector.MarkerPoseEstimator`:

* subscribes to ``sim/image`` (:data:`schemas.topics.IMAGE`); the Zenoh callback only
  parks the newest image in a one-slot mailbox and wakes the worker thread. A newer
  image that arrives while the previous one still waits replaces it (**latest-wins**):
  a stale pose is worth less than a fresh one, and the camera must never queue up
  behind a slow detector. Every replaced image is counted (``dropped``). In the
  deterministic lockstep (``NodeConfig.sync``, issue 19) every image is processed in
  order instead, and each measurement carries the image's episode, frame number and
  release stamp, so that the estimator takes it at a time fixed in sim time.
* the worker converts the image to gray once, runs the estimator with the intrinsics
  of the image header (so a scaled image works with its scaled intrinsics) - or, with
  a calibration (``NodeConfig.calibration``, :class:`models.realism.camera.CameraCalibration`,
  from the realism profile and ``--calibration-seed``), with the calibrated intrinsics
  for that image size and the calibrated lens distortion - and
  publishes one :class:`~schemas.perception.CameraPoseMeasurement` on
  ``vision/camera_pose`` per processed image, stamped (envelope and ``image_stamp``)
  with the image's exposure time.
* malformed input never stops the node. Undecodable bytes on the image key are counted
  by the bus (``decode_errors`` in the heartbeat). A decodable image the estimator
  cannot use (smaller than ``NodeConfig.min_image_side``, or an estimator failure) is
  counted as ``bad_images`` and answered with ``status="no_detection"``, so that every
  processed image gets exactly one answer. Any encoding of the image contract (bgr8,
  rgb8, bgra8, rgba8, mono8) and any size with its own intrinsics are valid input.
* a heartbeat :class:`~schemas.system.Status` on ``status/vision`` every
  ``status_period`` [s wall] with counters: images, detections, no_detection,
  dropped, bad_images, false_detections_injected, decode_errors (and per reason,
  ``decode_errors_<reason>``, e.g. ``decode_errors_schema_version``), received, gaps,
  callback_errors (of the image key), and processing times (receive -> published)
  [us]: last, median and p95 over the last 200 images.
* injected fault ``false[:p]@t0-t1`` (``--fault``, :mod:`common.faults`), judged at
  the image's exposure time: a fraction p of the successful detections is replaced
  by a false one, its position moved 5-50 cm in a random direction from the measured
  pose (rotation kept). An accumulator picks which (p = 0.5: every second detection,
  so never several in a row for p <= 0.5), a seeded generator draws the jumps: the
  same in every run. Counted as ``false_detections_injected``.
* Rerun (``recorder``): the camera image (gray, ``record_width`` px wide, every
  ``record_every``-th processed image) at ``vision/image`` with the detected marker
  corners as 2-D points, the measured pose under ``world/camera``, and the detection
  status as scalars (``plots/vision/detected``, ``n_markers``, ``reprojection_rms_px``,
  ``false_injected``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import rerun as rr

from common.bus import BusLike
from common.convert import matrix_from_pose, pose_from_matrix
from common.faults import Fault, FractionPicker, active
from common.node import Heartbeat, WaitingNode, subscription_counters
from common.recording import Recorder
from models.params import CameraIntrinsics
from models.realism.camera import CameraCalibration
from schemas import topics
from schemas.envelope import Envelope
from schemas.image import CameraImage
from schemas.perception import CameraPoseMeasurement
from schemas.system import Status
from schemas.types import Pose
from services.vision.detector import MarkerPoseEstimator, PoseResult, VisionError, to_gray

__all__ = ["NodeConfig", "VisionNode", "false_measurement", "intrinsics_of", "measure",
           "measurement_from_result"]

log = logging.getLogger(__name__)


@dataclass
class NodeConfig:
    """Settings of the vision node."""

    status_period: float = 1.0  # [s wall] between heartbeats
    min_image_side: int = 16  # [px] smaller images are answered with no_detection
    timing_window: int = 200  # images over which the processing-time percentiles run
    fault_seed: int = 0  # seed of the false-detection jumps
    false_jump: tuple[float, float] = (0.05, 0.50)  # [m] range of a false detection's jump
    record_every: int = 1  # log every n-th processed image into the recording
    record_width: int = 256  # [px] width of the logged image
    #: what vision believes about the camera; None: the header's pinhole, no distortion
    calibration: CameraCalibration | None = None
    #: deterministic lockstep (issue 19): every image is processed, in order (a queue, not
    #: the latest-wins mailbox), so that every frame gets its measurement
    sync: bool = False


def intrinsics_of(image: CameraImage,
                  calibration: CameraCalibration | None = None) -> CameraIntrinsics:
    """The pinhole intrinsics (3.4) carried in an image header, or what ``calibration``
    gives for an image of that size."""
    h = image.header
    fx, fy, cx, cy = h.fx, h.fy, h.cx, h.cy
    if calibration is not None:
        fx, fy, cx, cy = calibration.intrinsics(fx, fy, cx, cy, h.width)
    return CameraIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=h.width, height=h.height)


def measurement_from_result(result: PoseResult, image_stamp: float) -> CameraPoseMeasurement:
    """The wire message of one estimate (no pose and no error when there is no pose; a
    ``"rough"`` one with the candidates of a rejected but explained marker set)."""
    if not result.ok and result.rough_candidates:
        best, *others = result.rough_candidates
        return CameraPoseMeasurement(
            status="rough", pose_obj_in_cam=pose_from_matrix(best),
            alternatives=[pose_from_matrix(H) for H in others],
            marker_ids=list(result.marker_ids),
            reprojection_rms_px=float(result.reprojection_rms_px or 0.0),
            n_points=result.n_points, image_stamp=image_stamp)
    if not result.ok or result.transform_object_to_camera is None:
        return CameraPoseMeasurement(status="no_detection", marker_ids=list(result.marker_ids),
                                     n_points=result.n_points, image_stamp=image_stamp)
    return CameraPoseMeasurement(
        status="ok",
        pose_obj_in_cam=pose_from_matrix(result.transform_object_to_camera),
        marker_ids=list(result.marker_ids),
        reprojection_rms_px=float(result.reprojection_rms_px or 0.0),
        n_points=result.n_points,
        image_stamp=image_stamp,
    )


def measure(estimator: MarkerPoseEstimator, image: CameraImage, min_image_side: int = 16,
            calibration: CameraCalibration | None = None,
            ) -> tuple[CameraPoseMeasurement, PoseResult]:
    """Gray once, estimate with the header's (or the calibrated) intrinsics and the
    calibrated distortion, build the measurement.

    Never raises for a decoded image: an unusable one gives ``reason="bad_image"``.
    """
    h = image.header
    stamp = float(h.exposure_stamp)
    if min(h.width, h.height) < min_image_side:
        result = PoseResult("no_detection", reason="bad_image")
    else:
        try:
            distortion = None if calibration is None else calibration.distortion_coeffs
            result = estimator.estimate_gray(to_gray(image.pixels, h.encoding),
                                             intrinsics_of(image, calibration), distortion)
        except (VisionError, ValueError) as exc:
            log.debug("image at %.3f s unusable: %s", stamp, exc)
            result = PoseResult("no_detection", reason="bad_image")
    msg = measurement_from_result(result, stamp).model_copy(update={
        "episode": h.episode, "frame_index": h.frame_index, "release_stamp": h.release_stamp})
    return msg, result


def false_measurement(msg: CameraPoseMeasurement, rng: np.random.Generator,
                      jump: tuple[float, float] = (0.05, 0.50)) -> CameraPoseMeasurement:
    """``msg`` (status ok) with t_c^o moved by |jump| in [jump[0], jump[1]] [m], random
    direction (uniform on the sphere); the rotation and the rest are kept."""
    assert msg.pose_obj_in_cam is not None
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    length = rng.uniform(*jump)
    pose = msg.pose_obj_in_cam
    position = (np.asarray(pose.position, dtype=float) + length * direction).tolist()
    return msg.model_copy(update={"pose_obj_in_cam": Pose(position=position,
                                                          quat_wxyz=pose.quat_wxyz)})


class VisionNode(WaitingNode):
    """Subscribes to images, estimates on a worker thread, publishes measurements.

    ``VisionNode(bus)`` starts working at once; ``close()`` stops the worker and sends a
    last heartbeat.
    """

    def __init__(self, bus: BusLike, estimator: MarkerPoseEstimator | None = None,
                 config: NodeConfig | None = None, recorder: Recorder | None = None,
                 faults: list[Fault] | None = None) -> None:
        super().__init__()
        self.bus = bus
        self.estimator = estimator or MarkerPoseEstimator()
        self.config = config or NodeConfig()
        self.rec = recorder or Recorder("vision", None, "")
        self.faults = list(faults or [])
        self._false_pick = FractionPicker()  # which detections are made false
        self._rng = np.random.default_rng(self.config.fault_seed)
        self.counters = {"images": 0, "detections": 0, "no_detection": 0, "rough": 0,
                         "dropped": 0, "bad_images": 0, "false_detections_injected": 0}
        self._times_us: deque[int] = deque(maxlen=self.config.timing_window)
        self._pub_pose = bus.publisher(topics.CAMERA_POSE)
        self._last_stamp = 0.0
        self.heartbeat = Heartbeat(bus, "vision", self.status, lambda: self._last_stamp,
                                   self.config.status_period)
        self._cond = threading.Condition()
        self._pending: tuple[CameraImage, float] | None = None
        self._queue: deque[tuple[CameraImage, float]] = deque()  # sync: every image
        self._stop = threading.Event()
        self._sub = bus.subscribe(topics.IMAGE, self._on_image)
        self._worker = threading.Thread(target=self._run, name="vision worker", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------ callbacks
    def _on_image(self, _env: Envelope, image: CameraImage) -> None:
        received = time.perf_counter()
        with self._cond:
            if self.config.sync:
                self._queue.append((image, received))
                self._cond.notify()
                return
            if self._pending is not None:
                self.counters["dropped"] += 1
            self._pending = (image, received)
            self._cond.notify()

    # ------------------------------------------------------------ worker
    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or bool(self._queue)
                                    or self._stop.is_set(), timeout=self.config.status_period)
                if self._queue:
                    item = self._queue.popleft()
                else:
                    item, self._pending = self._pending, None
            if item is not None:
                try:
                    self._process(*item)
                except Exception:  # never let one image end the worker
                    log.exception("vision: processing an image failed")
                    self._answer_failed(item[0])
            self.heartbeat.beat()

    def _process(self, image: CameraImage, received: float) -> None:
        msg, result = measure(self.estimator, image, self.config.min_image_side,
                              self.config.calibration)
        injected = result.ok and self._inject_false(msg.image_stamp)
        if injected:
            msg = false_measurement(msg, self._rng, self.config.false_jump)
        with self._cond:  # counted before the answer leaves, so a peer never sees it early
            self.counters["images"] += 1
            if result.ok:
                self.counters["detections"] += 1
            else:
                self.counters["no_detection"] += 1
                self.counters["rough"] += int(msg.status == "rough")
                if result.reason == "bad_image":
                    self.counters["bad_images"] += 1
            self.counters["false_detections_injected"] += int(injected)
        self._last_stamp = msg.image_stamp
        self._pub_pose.put(msg, stamp=msg.image_stamp)
        self._times_us.append(int(round((time.perf_counter() - received) * 1e6)))
        if self.rec.enabled:
            try:
                self._record(image, msg, result, injected)
            except Exception:  # logging must never cost a measurement
                log.debug("vision: recording failed", exc_info=True)

    def _answer_failed(self, image: CameraImage) -> None:
        """An image whose processing raised still gets its one answer, ``no_detection``
        (the deterministic lockstep's estimator waits for every frame's measurement)."""
        h = image.header
        try:
            self._pub_pose.put(CameraPoseMeasurement(
                status="no_detection", image_stamp=h.exposure_stamp, episode=h.episode,
                frame_index=h.frame_index, release_stamp=h.release_stamp),
                stamp=h.exposure_stamp)
            with self._cond:
                self.counters["bad_images"] += 1
        except Exception:
            log.exception("vision: answering a failed image failed")

    def _inject_false(self, t: float) -> bool:
        """Whether the false-detection fault replaces the detection at sim time t [s]."""
        fault = active(self.faults, "false", t)
        if fault is None:
            return False
        return self._false_pick.hit(fault.fraction)

    # ------------------------------------------------------------ recording
    def _record(self, image: CameraImage, msg: CameraPoseMeasurement, result: PoseResult,
                injected: bool) -> None:
        """Image with the detected corners, measured pose and status, at the exposure time."""
        rec, h = self.rec, image.header
        rec.time(msg.image_stamp)
        rec.scalars("plots/vision/detected", float(result.ok))
        rec.scalars("plots/vision/n_markers", float(len(result.corners_px)))
        rec.scalars("plots/vision/false_injected", float(injected))
        if msg.reprojection_rms_px is not None:
            rec.scalars("plots/vision/reprojection_rms_px", msg.reprojection_rms_px)
        if msg.status == "ok" and msg.pose_obj_in_cam is not None:
            rec.transform("world/camera/object_measured", matrix_from_pose(msg.pose_obj_in_cam))
        if (self.counters["images"] - 1) % max(1, self.config.record_every):
            return
        width = min(self.config.record_width, h.width)
        scale = width / h.width
        pixels = image.pixels if h.encoding == "bgr8" else to_gray(image.pixels, h.encoding)
        rec.image_bgr("vision/image", pixels, max_width=width)
        if result.corners_px:
            ids = sorted(result.corners_px)
            points = np.concatenate([result.corners_px[i] for i in ids]) * scale
            rec.log("vision/image/corners", rr.Points2D(
                points, radii=1.5, labels=[f"{i}" for i in ids for _ in range(4)],
                colors=[(0, 255, 0) if result.ok else (255, 160, 0)] * len(points)))
        else:
            rec.log("vision/image/corners", rr.Clear(recursive=False))
        label = "false (injected)" if injected else (msg.status if result.ok
                                                      else f"{msg.status}: {result.reason}")
        rec.log("vision/status", rr.TextLog(label))

    # ------------------------------------------------------------ status
    def status_counters(self) -> dict[str, int]:
        """Counters of the heartbeat (processing times in [us])."""
        with self._cond:
            out = dict(self.counters)
        out.update(subscription_counters(self._sub.counters))
        times = np.asarray(self._times_us, dtype=float)
        if times.size:
            out["processing_us_last"] = int(times[-1])
            out["processing_us_p50"] = int(np.percentile(times, 50))
            out["processing_us_p95"] = int(np.percentile(times, 95))
        return out

    def status(self, state: str | None = None) -> Status:
        """The heartbeat message ("starting" until the first image, then "ok")."""
        counters = self.status_counters()
        if state is None:
            state = "ok" if counters["images"] else "starting"
        return Status(service="vision", state=state, counters=counters)

    def close(self) -> None:
        """Stop the worker, send a last heartbeat ("stopping")."""
        self.stop()
        self._sub.close()
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._worker.join(timeout=5.0)
        self.heartbeat.publish(self.status(state="stopping"))
