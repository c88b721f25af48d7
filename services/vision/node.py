"""The vision node: camera images in, object pose measurements out (Sec. 3.1, (3.6)).

Thin I/O around :class:`services.vision.detector.MarkerPoseEstimator`:

* subscribes to ``sim/image`` (:data:`schemas.topics.IMAGE`); the Zenoh callback only
  parks the newest image in a one-slot mailbox and wakes the worker thread. A newer
  image that arrives while the previous one still waits replaces it (**latest-wins**):
  a stale pose is worth less than a fresh one, and the camera must never queue up
  behind a slow detector. Every replaced image is counted (``dropped``).
* the worker converts the image to gray once, runs the estimator with the intrinsics
  of the image header (so a scaled image works with its scaled intrinsics), and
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
  dropped, bad_images, decode_errors, and processing times (receive -> published)
  [us]: last, median and p95 over the last 200 images.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.bus import Bus
from common.convert import pose_from_matrix
from models.params import CameraIntrinsics
from schemas import topics
from schemas.envelope import Envelope
from schemas.image import CameraImage
from schemas.perception import CameraPoseMeasurement
from schemas.system import Status
from services.vision.detector import MarkerPoseEstimator, PoseResult, VisionError, to_gray

__all__ = ["NodeConfig", "VisionNode", "intrinsics_of", "measure", "measurement_from_result"]

log = logging.getLogger(__name__)


@dataclass
class NodeConfig:
    """Settings of the vision node."""

    status_period: float = 1.0  # [s wall] between heartbeats
    min_image_side: int = 16  # [px] smaller images are answered with no_detection
    timing_window: int = 200  # images over which the processing-time percentiles run


def intrinsics_of(image: CameraImage) -> CameraIntrinsics:
    """The pinhole intrinsics (3.4) carried in an image header."""
    h = image.header
    return CameraIntrinsics(fx=h.fx, fy=h.fy, cx=h.cx, cy=h.cy, width=h.width, height=h.height)


def measurement_from_result(result: PoseResult, image_stamp: float) -> CameraPoseMeasurement:
    """The wire message of one estimate (no pose and no error when there is no pose)."""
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


def measure(estimator: MarkerPoseEstimator, image: CameraImage,
            min_image_side: int = 16) -> tuple[CameraPoseMeasurement, PoseResult]:
    """Gray once, estimate with the header's intrinsics, build the measurement.

    Never raises for a decoded image: an unusable one gives ``reason="bad_image"``.
    """
    h = image.header
    stamp = float(h.exposure_stamp)
    if min(h.width, h.height) < min_image_side:
        result = PoseResult("no_detection", reason="bad_image")
    else:
        try:
            result = estimator.estimate_gray(to_gray(image.pixels, h.encoding),
                                             intrinsics_of(image))
        except (VisionError, ValueError) as exc:
            log.debug("image at %.3f s unusable: %s", stamp, exc)
            result = PoseResult("no_detection", reason="bad_image")
    return measurement_from_result(result, stamp), result


class VisionNode:
    """Subscribes to images, estimates on a worker thread, publishes measurements.

    ``VisionNode(bus)`` starts working at once; ``close()`` stops the worker and sends a
    last heartbeat.
    """

    def __init__(self, bus: Bus, estimator: MarkerPoseEstimator | None = None,
                 config: NodeConfig | None = None) -> None:
        self.bus = bus
        self.estimator = estimator or MarkerPoseEstimator()
        self.config = config or NodeConfig()
        self.counters = {"images": 0, "detections": 0, "no_detection": 0, "dropped": 0,
                         "bad_images": 0}
        self._times_us: deque[int] = deque(maxlen=self.config.timing_window)
        self._pub_pose = bus.publisher(topics.CAMERA_POSE)
        self._pub_status = bus.publisher(topics.STATUS.resolve(service="vision"))
        self._image_key = bus.key(topics.IMAGE.key)
        self._cond = threading.Condition()
        self._pending: tuple[CameraImage, float] | None = None
        self._stop = threading.Event()
        self._last_status = 0.0
        self._last_stamp = 0.0
        self._worker = threading.Thread(target=self._run, name="vision worker", daemon=True)
        self._worker.start()
        self._sub = bus.subscribe(topics.IMAGE, self._on_image)

    # ------------------------------------------------------------ callbacks
    def _on_image(self, _env: Envelope, image: CameraImage) -> None:
        received = time.perf_counter()
        with self._cond:
            if self._pending is not None:
                self.counters["dropped"] += 1
            self._pending = (image, received)
            self._cond.notify()

    # ------------------------------------------------------------ worker
    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._stop.is_set(),
                                    timeout=self.config.status_period)
                item, self._pending = self._pending, None
            if item is not None:
                try:
                    self._process(*item)
                except Exception:  # never let one image end the worker
                    log.exception("vision: processing an image failed")
            self.publish_status()

    def _process(self, image: CameraImage, received: float) -> None:
        msg, result = measure(self.estimator, image, self.config.min_image_side)
        with self._cond:  # counted before the answer leaves, so a peer never sees it early
            self.counters["images"] += 1
            if result.ok:
                self.counters["detections"] += 1
            else:
                self.counters["no_detection"] += 1
                if result.reason == "bad_image":
                    self.counters["bad_images"] += 1
        self._last_stamp = msg.image_stamp
        self._pub_pose.put(msg, stamp=msg.image_stamp)
        self._times_us.append(int(round((time.perf_counter() - received) * 1e6)))

    # ------------------------------------------------------------ status
    def status_counters(self) -> dict[str, int]:
        """Counters of the heartbeat (processing times in [us])."""
        with self._cond:
            out = dict(self.counters)
        image_counters = self.bus.counters().get(self._image_key)
        out["decode_errors"] = image_counters.decode_errors if image_counters else 0
        out["received"] = image_counters.received if image_counters else 0
        times = np.asarray(self._times_us, dtype=float)
        if times.size:
            out["processing_us_last"] = int(times[-1])
            out["processing_us_p50"] = int(np.percentile(times, 50))
            out["processing_us_p95"] = int(np.percentile(times, 95))
        return out

    def publish_status(self, force: bool = False, state: str | None = None) -> None:
        """Send a heartbeat if ``status_period`` passed (or ``force``)."""
        now = time.monotonic()
        if not force and now - self._last_status < self.config.status_period:
            return
        self._last_status = now
        counters = self.status_counters()
        if state is None:
            state = "ok" if counters["images"] else "starting"
        self._pub_status.put(Status(service="vision", state=state, counters=counters),
                             stamp=self._last_stamp)

    def close(self) -> None:
        """Stop the worker, send a last heartbeat ("stopping")."""
        self._sub.close()
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._worker.join(timeout=5.0)
        self.publish_status(force=True, state="stopping")
