"""The vision node with a mocked sim and a mocked estimator: over real Zenoh on loopback
(``stack``) and on the in-memory bus (``memory_stack``: synchronous delivery to the
node's mailbox, the same wire format)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from common.bus import Bus, BusConfig, BusLike, MemoryNetwork
from common.convert import matrix_from_pose
from models.params import CAMERA
from schemas import topics
from schemas.image import CameraImage
from services.vision.node import NodeConfig, VisionNode
from tests.processes import render_frame_from_b
from tests.waiting import LOADED_S, wait_until

INTRINSICS = CAMERA.scaled(0.5)


@pytest.fixture(scope="module")
def rendered():
    """One 512^2 frame of the object from (6.1b) and its truth H_c^o."""
    return render_frame_from_b(0.5)


def _image(pixels: np.ndarray, stamp: float, encoding: str = "bgr8",
           intrinsics=INTRINSICS) -> CameraImage:
    return CameraImage.from_array(pixels, encoding=encoding, exposure_stamp=stamp,
                                  fx=intrinsics.fx, fy=intrinsics.fy,
                                  cx=intrinsics.cx, cy=intrinsics.cy)


class MockEstimator:
    """Collects every CameraPoseMeasurement and every vision heartbeat."""

    def __init__(self, bus: BusLike) -> None:
        self.poses: list = []
        self.statuses: list = []
        self._cond = threading.Condition()
        bus.subscribe(topics.CAMERA_POSE, self._on_pose)
        bus.subscribe(topics.STATUS, lambda env, st: self.statuses.append(st))

    def _on_pose(self, env, msg) -> None:
        with self._cond:
            self.poses.append((env, msg))
            self._cond.notify_all()

    def wait(self, n: int, timeout: float = 10.0) -> list:
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.poses) >= n, timeout), (
                f"got {len(self.poses)} of {n} measurements")
            return list(self.poses)


@pytest.fixture
def stack(free_port: int, namespace: str):
    vision_bus = Bus(BusConfig.loopback(namespace, "vision", listen_port=free_port))
    sim_bus = Bus(BusConfig.loopback(namespace, "sim", connect_ports=(free_port,)))
    est_bus = Bus(BusConfig.loopback(namespace, "estimator", connect_ports=(free_port,)))
    node = VisionNode(vision_bus, config=NodeConfig(status_period=0.1))
    estimator = MockEstimator(est_bus)
    image_pub = sim_bus.publisher(topics.IMAGE)
    assert image_pub.wait_for_subscribers(LOADED_S)
    assert node._pub_pose.wait_for_subscribers(LOADED_S)
    assert node.heartbeat._pub.wait_for_subscribers(LOADED_S)
    yield node, image_pub, estimator, sim_bus
    node.close()
    for bus in (sim_bus, est_bus, vision_bus):
        bus.close()


@pytest.fixture
def memory_stack():
    net = MemoryNetwork()
    node = VisionNode(net.bus("vision"), config=NodeConfig(status_period=0.1))
    estimator = MockEstimator(net.bus("estimator"))
    sim_bus = net.bus("sim")
    yield node, sim_bus.publisher(topics.IMAGE), estimator, sim_bus
    node.close()


def test_pose_with_stamps_carried_through(stack, rendered) -> None:
    """A rendered image gives an ok pose stamped with the image's exposure time."""
    node, pub, est, _ = stack
    pixels, truth = rendered
    pub.put(_image(pixels, 1.234), stamp=1.234)
    env, msg = est.wait(1)[0]
    assert msg.status == "ok"
    assert env.stamp == pytest.approx(1.234) and msg.image_stamp == pytest.approx(1.234)
    assert env.source == "vision"
    H = matrix_from_pose(msg.pose_obj_in_cam)
    assert np.linalg.norm(H[:3, 3] - truth[:3, 3]) < 0.005
    assert msg.n_points == 4 * len(msg.marker_ids) >= 8
    assert msg.reprojection_rms_px is not None and msg.reprojection_rms_px < 1.5


def test_blank_image_is_no_detection(memory_stack) -> None:
    node, pub, est, _ = memory_stack
    pub.put(_image(np.zeros((512, 512, 3), np.uint8), 0.5), stamp=0.5)
    env, msg = est.wait(1)[0]
    assert msg.status == "no_detection"
    assert msg.pose_obj_in_cam is None and msg.reprojection_rms_px is None
    assert env.stamp == pytest.approx(0.5) and msg.image_stamp == pytest.approx(0.5)
    assert node.counters["no_detection"] == 1 and node.counters["detections"] == 0


def test_garbage_and_odd_images_are_counted_not_fatal(memory_stack, rendered) -> None:
    """Garbage bytes are decode errors; a tiny image is a bad image; an rgb8 one works."""
    node, pub, est, sim_bus = memory_stack
    pixels, _ = rendered
    sim_bus.put_raw(topics.IMAGE.key, b"\x00garbage")
    sim_bus.put_raw(topics.IMAGE.key, b"")
    pub.put(_image(np.zeros((8, 8, 3), np.uint8), 1.0), stamp=1.0)
    est.wait(1)
    pub.put(_image(np.ascontiguousarray(pixels[:, :, ::-1]), 2.0, encoding="rgb8"), stamp=2.0)
    poses = est.wait(2)
    assert [m.status for _, m in poses] == ["no_detection", "ok"]
    assert [m.image_stamp for _, m in poses] == [1.0, 2.0]
    # a heartbeat sent after both images were counted (nothing else is sent)
    beat = wait_until(lambda: next((s for s in reversed(est.statuses)
                                    if s.counters.get("images", 0) >= 2), None),
                      5.0, "a vision heartbeat counting both images",
                      observe=lambda: [s.counters for s in est.statuses[-1:]])
    counters = node.status_counters()
    assert counters["decode_errors"] == 2
    assert counters["bad_images"] == 1 and counters["images"] == 2
    assert node._worker.is_alive()
    assert beat.service == "vision" and beat.state == "ok"
    assert beat.counters["decode_errors"] == 2 and beat.counters["detections"] == 1
    assert "processing_us_p95" in beat.counters


def test_latest_wins_under_a_burst(stack, rendered) -> None:
    """A burst of images: each is answered or counted as dropped; the newest is answered."""
    node, pub, est, _ = stack
    pixels, _ = rendered
    n = 12
    for k in range(n):
        pub.put(_image(pixels, 0.1 * (k + 1)), stamp=0.1 * (k + 1))
    wait_until(lambda: len(est.poses) + node.counters["dropped"] >= n, 10.0,
               "every image of the burst answered or dropped",
               observe=lambda: (len(est.poses), node.counters["dropped"]))
    stamps = [m.image_stamp for _, m in est.poses]
    assert len(stamps) + node.counters["dropped"] == n
    assert stamps == sorted(stamps)
    assert stamps[-1] == pytest.approx(0.1 * n)
    assert all(m.status == "ok" for _, m in est.poses)


def test_decode_errors_by_reason_in_the_heartbeat(stack, rendered) -> None:
    """A wrong schema version is not processed and is counted under its reason."""
    import struct

    from schemas.wire import encode

    node, pub, est, sim_bus = stack
    pixels, _ = rendered
    frame = encode(_image(pixels, 0.7), stamp=0.7, seq=0, source="stray")
    bad = frame[:6] + struct.pack("<H", 99) + frame[8:]
    # raw puts are dropped by default when the link is congested (a 3 MB frame under a
    # loaded machine: seen once with three test workers): block, as the image topic does
    block = {"congestion_control": zenoh.CongestionControl.BLOCK}
    sim_bus.session.put(sim_bus.key(topics.IMAGE.key), bad, **block)
    sim_bus.session.put(sim_bus.key(topics.IMAGE.key), frame[:100], **block)
    # then a good frame on the same path: once it is answered, the bad ones were handled
    marker = encode(_image(pixels, 0.8), stamp=0.8, seq=1, source="stray")
    sim_bus.session.put(sim_bus.key(topics.IMAGE.key), marker, **block)
    est.wait(1)
    counters = node.status_counters()
    assert counters["decode_errors_schema_version"] == 1
    assert counters["decode_errors_truncated"] == 1
    assert counters["images"] == 1  # the good one only
    assert [m.image_stamp for _, m in est.poses] == [0.8]


def test_rerun_recording_of_vision_verifies(free_port: int, namespace: str, rendered,
                                            tmp_path) -> None:
    """Image with marker corners, measured pose and status go into vision.rrd."""
    from common.recording import Recorder, verify_recording

    pixels, _ = rendered
    rec = Recorder("vision", tmp_path, "test-recording")
    with Bus(BusConfig.loopback(namespace, "vision", listen_port=free_port)) as bus:
        node = VisionNode(bus, config=NodeConfig(status_period=0.1), recorder=rec)
        node._process(_image(pixels, 0.1), time.perf_counter())
        node._process(_image(np.zeros_like(pixels), 0.2), time.perf_counter())
        node.close()
    rec.close()
    assert node.counters["detections"] == 1 and node.counters["no_detection"] == 1
    path = tmp_path / "vision.rrd"
    assert path.stat().st_size > 5000
    assert verify_recording(path)
