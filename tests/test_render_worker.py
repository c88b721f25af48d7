"""The render worker (issue 15, item 1): frames off the physics loop, the same pixels as
in the loop, no frame lost when the worker dies, and the node's release of frames."""

from __future__ import annotations

import os
import pickle
import signal
import threading
import time

import numpy as np
import pytest

from common.bus import MemoryNetwork
from models.params import TIME_STEP
from models.realism import Realism
from models.robot import Robot
from schemas import topics
from schemas.robot import JointTorqueCommand
from services.sim.camera import EglMirror, SceneSnapshot
from services.sim.camera_sensor import CameraMotion
from services.sim.core import SimConfig, SimCore
from services.sim.node import NodeConfig, SimNode
from services.sim.render_worker import InlineRenderer, RenderJob, RenderWorker

SCALE = 0.25


@pytest.fixture(scope="module")
def core():
    c = SimCore(SimConfig(camera_scale=SCALE, realism=Realism.default()))
    yield c
    c.close()


def _job(core: SimCore, job_id: int, occlude: bool = False) -> RenderJob:
    H = core.world.transform_camera_to_base()
    points = None
    if occlude:
        H_co = np.linalg.inv(H) @ core.world.transform_object_to_base()
        points = H_co[:3, 3][None, :] + np.array([[0.02, 0.02, 0.0], [-0.02, -0.02, 0.0]])
    return RenderJob(job_id=job_id, step=core.step_index,
                     scene=SceneSnapshot.capture(core.world.client),
                     transform_camera_to_base=H, intrinsics=core.config.intrinsics(),
                     motion=CameraMotion(v=np.array([0.2, 0.0, 0.1]),
                                         omega=np.array([0.0, 0.3, 0.1]), depth=0.6),
                     lighting_gain=1.1, seed=7, occlude_points_camera=points)


def test_a_snapshot_renders_the_same_pixels_as_the_live_client() -> None:
    """Also after the object was rebuilt for another episode's marker print. (Its own
    cell: unloading an EGL plugin changes what the other mirrors of the process draw,
    see services.sim.camera.)"""
    core = SimCore(SimConfig(camera_scale=SCALE, realism=Realism.default()))
    mirror = EglMirror()
    try:
        K = core.config.intrinsics()
        for seed in (0, 5):
            core.reset(core.arm_state().q, core.world.transform_object_to_base(), seed=seed)
            for _ in range(5):
                core.step()
            snap = pickle.loads(pickle.dumps(SceneSnapshot.capture(core.world.client)))
            live = core.render()
            drawn = mirror.render_bgr(snap, core.world.transform_camera_to_base(), K)
            assert np.array_equal(live, drawn)
            assert live.std() > 5  # a real picture, not a blank
    finally:
        mirror.close()
        core.close()


def test_worker_frames_equal_inline_frames_and_survive_a_killed_worker(core) -> None:
    """Render, occlusion paint and the whole sensor model in the worker give the inline
    pixels; a killed worker's jobs are rendered in the sim's process, none is lost."""
    cam = core.config.realism.camera
    inline = InlineRenderer(cam, lambda job: core.render())
    worker = RenderWorker(cam)
    try:
        assert worker.alive
        for job_id, occlude in ((1, False), (2, True)):
            job = _job(core, job_id, occlude)
            worker.submit(job)
            inline.submit(job)
            got, want = worker.take(job_id, 60.0), inline.take(job_id, None)
            assert got.occluded == want.occluded == occlude
            assert np.array_equal(got.pixels, want.pixels)
            core.step()
        # two jobs queued, the worker killed before it answers both
        jobs = [_job(core, 3), _job(core, 4, occlude=True)]
        for job in jobs:
            worker.submit(job)
        os.kill(worker.pid, signal.SIGKILL)
        frames = [worker.take(job.job_id, 60.0) for job in jobs]
        assert not worker.alive and worker.failures == 1
        for job, frame in zip(jobs, frames, strict=True):
            inline.submit(job)
            assert np.array_equal(frame.pixels, inline.take(job.job_id, None).pixels)
        worker.submit(_job(core, 5))  # rendered here from now on
        assert worker.take(5, None) is not None
    finally:
        worker.close()


def test_take_without_waiting_is_none_until_the_frame_is_there(core) -> None:
    worker = RenderWorker(core.config.realism.camera)
    try:
        worker.submit(_job(core, 1))
        assert worker.take(1, None) is None  # a render takes far longer than this call
        assert worker.outstanding in (0, 1)
        assert worker.take(1, 60.0) is not None
        assert worker.outstanding == 0
        worker.submit(_job(core, 2))
        worker.discard()  # a new episode: the frame of the old one is dropped
        assert worker.take(2, 0.5) is None and worker.alive
    finally:
        worker.close()


class _Controller:
    """Answers every joint state with the gravity torque of that step."""

    def __init__(self, bus) -> None:
        self.robot = Robot()
        self.pub = bus.publisher(topics.TORQUE)
        self.images: list[tuple[float, bytes]] = []
        self.lock = threading.Lock()
        bus.subscribe(topics.JOINT_STATE, self._on_state)
        bus.subscribe(topics.IMAGE, self._on_image)

    def _on_state(self, env, msg) -> None:
        self.pub.put(JointTorqueCommand(tau=self.robot.gravity(np.asarray(msg.q)),
                                        step=int(round(env.stamp / TIME_STEP))),
                     stamp=env.stamp)

    def _on_image(self, env, img) -> None:
        with self.lock:
            self.images.append((env.stamp, img.pixels.tobytes()))


def _lockstep_images(render_worker: bool, steps: int) -> tuple[list, dict]:
    net = MemoryNetwork()
    core = SimCore(SimConfig(camera_scale=SCALE, realism=Realism.default()))
    node = SimNode(net.bus("sim"), core, NodeConfig(camera_rate=20.0,
                                                    render_worker=render_worker))
    ctl = _Controller(net.bus("controller"))
    try:
        node.run(max_steps=steps)
    finally:
        node.close()
        core.close()
    return ctl.images, dict(node.counters)


def test_lockstep_frames_are_the_same_with_and_without_the_worker() -> None:
    """Same stamps and pixels as frames rendered in the loop (whose release at exposure
    plus latency tests/test_camera_sensor.py checks)."""
    with_worker, counters = _lockstep_images(True, 260)
    inline, inline_counters = _lockstep_images(False, 260)
    assert [t for t, _ in with_worker] == pytest.approx([0.0, 0.05, 0.1, 0.15, 0.2])
    assert with_worker == inline
    assert counters["images"] == inline_counters["images"] == 5
    assert counters["render_worker_failures"] == 0 and counters["frames_late"] == 0


def test_realtime_leaves_out_an_exposure_that_finds_the_worker_busy() -> None:
    class Busy(InlineRenderer):
        outstanding = 1  # a frame still on its way

    net = MemoryNetwork()
    core = SimCore(SimConfig(camera_scale=SCALE))
    node = SimNode(net.bus("sim"), core, NodeConfig(mode="realtime", camera_rate=20.0,
                                                    render_worker=False))
    try:
        node._renderer = Busy(core.config.realism.camera, lambda job: core.render())
        node.run(max_steps=120)
        assert node.counters["frames_skipped_render_busy"] == 3  # steps 0, 50, 100
        assert node.counters["images"] == 0
    finally:
        node.close()
        core.close()


def test_the_service_uses_the_worker_in_realtime_and_not_in_lockstep() -> None:
    from services.sim.__main__ import render_worker_on

    assert render_worker_on("auto", "realtime") and not render_worker_on("auto", "lockstep")
    assert render_worker_on("on", "lockstep") and not render_worker_on("off", "realtime")


def test_realtime_with_the_worker_accounts_for_every_exposure() -> None:
    """Each exposure is published (on time or late), left out because the worker was
    busy, or still on its way when the loop stops: none disappears."""
    net = MemoryNetwork()
    core = SimCore(SimConfig(camera_scale=SCALE))
    node = SimNode(net.bus("sim"), core, NodeConfig(mode="realtime", camera_rate=20.0,
                                                    render_worker=True))
    try:
        assert isinstance(node._renderer, RenderWorker)
        for _ in range(100):  # until the first frame (its render loads the mirror) is out
            node.run(max_steps=100)
            if node.counters["images"] >= 2:
                break
        c = node.counters
        exposures = (core.step_index - 1) // 50 + 1  # steps 0, 50, 100, ...
        assert c["images"] >= 2
        assert c["images"] + c["frames_skipped_render_busy"] + len(node._frames) == exposures
        assert c["frames_late"] <= c["images"] and c["render_worker_failures"] == 0
    finally:
        node.close()
        core.close()


def test_a_stuck_worker_is_replaced_after_its_stall_timeout(core) -> None:
    """realtime polls without waiting: a worker that stops answering (SIGSTOP) is caught
    by the age of its oldest job, and the job is rendered here."""
    worker = RenderWorker(core.config.realism.camera, stall_timeout=1.0)
    try:
        os.kill(worker.pid, signal.SIGSTOP)
        worker.submit(_job(core, 1))
        assert worker.take(1, None) is None and worker.outstanding == 1
        deadline = time.monotonic() + 20.0
        while worker.outstanding and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not worker.alive and worker.failures == 1
        assert worker.take(1, None) is not None
    finally:
        worker.close()


def test_the_node_counts_a_failure_noticed_outside_take() -> None:
    """A worker killed while idle is noticed by the realtime exposure's busy check; the
    episode's counter and the heartbeat's alive gauge say so, frames keep coming."""
    net = MemoryNetwork()
    core = SimCore(SimConfig(camera_scale=SCALE))
    node = SimNode(net.bus("sim"), core, NodeConfig(mode="realtime", camera_rate=20.0,
                                                    render_worker=True))
    try:
        for _ in range(100):
            node.run(max_steps=50)
            if node.counters["images"] >= 1 and not node._frames:
                break
        assert node.status().counters["render_worker_alive"] == 1
        os.kill(node._renderer.pid, signal.SIGKILL)
        node._renderer._proc.wait(10)
        images = node.counters["images"]
        node.run(max_steps=120)
        assert node.counters["render_worker_failures"] == 1
        assert node.status().counters["render_worker_alive"] == 0
        assert node.counters["images"] > images and node.counters["frames_lost_render"] == 0
    finally:
        node.close()
        core.close()


def _can_raise_priority() -> bool:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0) - 1)
        os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0) + 1)
        return True
    except PermissionError:
        return False


@pytest.mark.skipif(not _can_raise_priority(),
                    reason="a worker can only be started at the loop's raised priority, and "
                    "go back from it, with root or CAP_SYS_NICE (CI runs as root)")
def test_the_worker_leaves_the_loops_priority(core) -> None:
    """Started by a sim at the loop's niceness, the worker renders at normal priority."""
    before = os.getpriority(os.PRIO_PROCESS, 0)
    os.setpriority(os.PRIO_PROCESS, 0, -5)
    try:
        worker = RenderWorker(core.config.realism.camera)
    finally:
        os.setpriority(os.PRIO_PROCESS, 0, before)
    try:
        assert worker.alive
        assert os.getpriority(os.PRIO_PROCESS, worker.pid) == 0
        assert os.sched_getaffinity(worker.pid) == set(range(os.cpu_count()))
    finally:
        worker.close()
