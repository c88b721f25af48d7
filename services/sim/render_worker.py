"""The camera's frames rendered off the physics loop (issue 15, item 1).

At an exposure step the sim takes a :class:`~services.sim.camera.SceneSnapshot` of its
client (~1 ms, a few kB) and hands a :class:`RenderJob` to a renderer; the frame is due
``latency`` steps later (the camera's delivery latency, :mod:`services.sim.node`). Two
renderers with one interface (``submit``, ``take``, ``outstanding``, ``discard``,
``close``):

* :class:`InlineRenderer`: renders at ``submit`` in the sim's own process (the
  TinyRenderer backend, lockstep by default, or ``--render-worker off``);
* :class:`RenderWorker`: a process of its own (``python -m services.sim.render_worker``,
  joined by a socket pair; its own PyBullet client holding
  the visual scene, an :class:`~services.sim.camera.EglMirror` that follows the
  snapshots) renders and runs the sensor model while the sim steps on. Jobs are done in
  order; ``take`` returns a job's frame, waiting for it up to a wall-clock timeout.

Both run :class:`FrameRenderer`: the pinhole render (3.1)-(3.5), the occlusion fault's
paint, then the sensor model (:class:`~services.sim.camera_sensor.CameraSensor`, its
noise seeded by the episode seed and the exposure step). A frame is therefore the same,
pixel for pixel, whichever renderer drew it (tested), and a lockstep run does not depend
on which one ran. A worker that dies, fails or misses the timeout is replaced by an
in-process snapshot renderer for the rest of the run: the jobs it held are rendered again
from their snapshots, so no frame is lost; the failure is counted and logged.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np

from models.params import CameraIntrinsics
from models.realism import CameraRealism
from services.sim.camera import EglMirror, SceneSnapshot, paint_over_points
from services.sim.camera_sensor import CameraMotion, CameraSensor, frame_rng

__all__ = ["FrameRenderer", "InlineRenderer", "RenderJob", "RenderWorker",
           "RenderWorkerError", "RenderedFrame", "snapshot_renderer"]

log = logging.getLogger(__name__)

#: colour of the occlusion fault's paint (mid grey)
OCCLUSION_COLOUR = (128, 128, 128)
#: [s wall] for the worker process to start and load its renderer
WORKER_START_TIMEOUT = 60.0
#: [s wall] for a killed worker to exit (its EGL teardown is slow under load)
KILL_WAIT_S = 10.0


class RenderWorkerError(RuntimeError):
    """The render worker failed: it did not start, died, or missed its timeout."""


@dataclass(frozen=True)
class RenderJob:
    """Everything one frame needs, taken at its exposure step (picklable)."""

    job_id: int  # unique over the renderer's life (steps restart with every episode)
    step: int  # exposure step k; the frame's noise is seeded with (seed, step)
    scene: SceneSnapshot | None  # None: an inline renderer draws the live client
    transform_camera_to_base: np.ndarray  # H_0^c at the exposure
    intrinsics: CameraIntrinsics
    motion: CameraMotion | None  # the camera's motion over the exposure (blur)
    lighting_gain: float
    seed: int  # the episode seed
    occlude_points_camera: np.ndarray | None = None  # occlusion fault: paint over these


@dataclass(frozen=True)
class RenderedFrame:
    """One job's frame: BGR uint8 pixels, whether the occlusion fault painted them, and
    the wall time [s] the renderer took."""

    job_id: int
    pixels: np.ndarray
    occluded: bool
    render_s: float


class FrameRenderer:
    """Render plus sensor model of one job; ``draw(job)`` gives the pinhole render."""

    def __init__(self, camera: CameraRealism,
                 draw: Callable[[RenderJob], np.ndarray]) -> None:
        self.camera = camera
        self.draw = draw
        self.sensor = CameraSensor(camera) if camera.sensor_on else None

    def render(self, job: RenderJob) -> RenderedFrame:
        """The frame of ``job`` (the render, the occlusion fault's paint, the sensor)."""
        t0 = time.perf_counter()
        pixels = self.draw(job)
        occluded = False
        if job.occlude_points_camera is not None:
            occluded = paint_over_points(pixels, job.occlude_points_camera, job.intrinsics,
                                         OCCLUSION_COLOUR)
        if self.sensor is not None:
            pixels = self.sensor.apply(pixels, job.intrinsics, lighting_gain=job.lighting_gain,
                                       motion=job.motion, rng=frame_rng(job.seed, job.step))
        return RenderedFrame(job.job_id, pixels, occluded, time.perf_counter() - t0)


def snapshot_renderer(camera: CameraRealism) -> tuple[FrameRenderer, EglMirror]:
    """A :class:`FrameRenderer` that draws jobs' snapshots with an EGL mirror of its
    own (in this process), and the mirror (to close)."""
    mirror = EglMirror()

    def draw(job: RenderJob) -> np.ndarray:
        if job.scene is None:
            raise RenderWorkerError("a snapshot renderer needs the job's scene snapshot")
        return mirror.render_bgr(job.scene, job.transform_camera_to_base, job.intrinsics)

    return FrameRenderer(camera, draw), mirror


class InlineRenderer:
    """Renders at ``submit``, in this process (``draw`` as for :class:`FrameRenderer`)."""

    failures = 0
    lost = 0
    alive = True

    def __init__(self, camera: CameraRealism, draw: Callable[[RenderJob], np.ndarray]) -> None:
        self._renderer = FrameRenderer(camera, draw)
        self._done: dict[int, RenderedFrame] = {}

    @property
    def outstanding(self) -> int:
        """Jobs whose frame is not ready yet: never any."""
        return 0

    def submit(self, job: RenderJob) -> None:
        """Render ``job`` now."""
        self._done[job.job_id] = self._renderer.render(job)

    def take(self, job_id: int, timeout: float | None) -> RenderedFrame | None:
        """The job's frame (always ready)."""
        return self._done.pop(job_id, None)

    def discard(self) -> None:
        """Forget the frames not taken (a new episode)."""
        self._done.clear()

    def close(self) -> None:
        """Forget the frames not taken."""
        self._done.clear()


def _leave_the_loop_scheduling() -> None:
    """Back to normal priority on any CPU, in a session of its own: the worker is
    started by the sim, whose realtime priority and CPU set (``launcher.scheduling``)
    are the 1 kHz loop's, not the renderer's, and so is the weight of the sim's session
    where the kernel schedules by session autogroup (a new session is a new autogroup at
    normal weight). Lowering one's own priority, widening one's own CPU set and leaving
    a session need no privilege; where the OS refuses, the worker renders as it is. (The
    worker then gets no signal of the sim's process group: it ends when the sim closes
    its end, or dies.)"""
    try:
        os.setsid()
    except OSError:  # already a session leader
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except OSError:
        pass
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (OSError, AttributeError):
        pass


def _worker_main(conn: Connection, camera: CameraRealism) -> None:
    """The worker process: render jobs in order until the socket closes or says stop.
    SIGTERM and SIGINT are ignored: the supervisor signals the sim's whole process
    group at shutdown, and the worker ends when the sim closes its end."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _leave_the_loop_scheduling()
    try:
        renderer, mirror = snapshot_renderer(camera)
    except Exception as exc:  # reported to the parent, which falls back
        conn.send(("failed", repr(exc)))
        return
    conn.send(("ready", None))
    try:
        while True:
            try:
                job = conn.recv()
            except (EOFError, OSError):  # the sim is gone
                break
            if job is None:
                break
            try:
                frame = renderer.render(job)
            except Exception as exc:  # the parent renders the job itself
                conn.send(("error", (job.job_id, repr(exc))))
                continue
            try:
                conn.send(("frame", frame))
            except OSError:  # the sim is gone
                break
    finally:
        mirror.close()


class RenderWorker:
    """Frames rendered by a process of its own (module docstring).

    ``take(job_id, timeout)`` returns the job's frame, waiting for it up to ``timeout``
    [s wall] (None: do not wait, and None when it is not ready). A worker that fails
    (start, death, an error, ``take``'s timeout, or a job without its frame for
    ``stall_timeout`` [s wall], which also catches a stuck worker in realtime) is
    replaced by an in-process snapshot renderer: every job not yet taken is rendered
    there; ``failures`` counts the failure, ``lost`` the frames that could not be
    rendered even there.
    """

    def __init__(self, camera: CameraRealism,
                 start_timeout: float = WORKER_START_TIMEOUT,
                 stall_timeout: float = 30.0) -> None:
        self.camera = camera
        self.failures = 0
        self.lost = 0  # frames that could not be rendered at all (after a failure)
        #: [s wall] a job older than this without its frame: the worker is stuck
        self.stall_timeout = stall_timeout
        self._jobs: dict[int, RenderJob] = {}  # submitted, frame not yet received
        self._submitted: dict[int, float] = {}  # job id -> wall time of submission
        self._done: dict[int, RenderedFrame] = {}  # received, not yet taken
        self._fallback: FrameRenderer | None = None
        self._fallback_mirror: EglMirror | None = None
        self._closed = False
        parent, child = socket.socketpair()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "services.sim.render_worker", str(child.fileno())],
            pass_fds=(child.fileno(),), env=os.environ.copy())
        child.close()
        self._conn = Connection(parent.detach())
        self._conn.send(camera)
        try:
            if not self._conn.poll(start_timeout):
                raise RenderWorkerError(f"the render worker did not start in {start_timeout} s")
            kind, detail = self._conn.recv()
            if kind != "ready":
                raise RenderWorkerError(f"the render worker could not start: {detail}")
        except (RenderWorkerError, EOFError, OSError) as exc:
            self._fail(str(exc))

    @property
    def alive(self) -> bool:
        """Whether frames are still rendered by the worker process."""
        return self._fallback is None

    @property
    def pid(self) -> int | None:
        """The worker's process id."""
        return self._proc.pid

    @property
    def outstanding(self) -> int:
        """Jobs submitted whose frame has not arrived yet (a worker stuck on one for
        longer than ``stall_timeout`` is replaced here)."""
        self._receive(0.0)
        self._check_stall()
        return len(self._jobs)

    def _check_stall(self) -> None:
        if self._jobs and self._fallback is None:
            oldest = min(self._submitted.get(j, time.monotonic()) for j in self._jobs)
            if time.monotonic() - oldest > self.stall_timeout:
                self._fail(f"no frame from the render worker in {self.stall_timeout} s")

    def submit(self, job: RenderJob) -> None:
        """Queue ``job``; returns at once (the frame comes through ``take``)."""
        if self._closed:
            raise RenderWorkerError("the render worker is closed")
        if self._fallback is not None:
            self._render_here(job)
            return
        self._jobs[job.job_id] = job
        self._submitted[job.job_id] = time.monotonic()
        try:
            self._conn.send(job)
        except OSError as exc:
            self._fail(f"the render worker is gone ({exc!r})")

    def take(self, job_id: int, timeout: float | None) -> RenderedFrame | None:
        """The frame of ``job_id``: waits up to ``timeout`` [s wall] for it (None: no
        wait, None if not ready); after a failure of the worker it is rendered here."""
        if self._fallback is None and job_id in self._jobs:
            if timeout is None:
                self._receive(0.0)
                self._check_stall()
            else:
                deadline = time.monotonic() + timeout
                while job_id in self._jobs and self._fallback is None:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self._fail(f"no frame from the render worker in {timeout} s")
                        break
                    self._receive(left)
        return self._done.pop(job_id, None)

    def discard(self) -> None:
        """Forget every job and frame not taken (a new episode): late frames are dropped."""
        self._receive(0.0)
        self._done.clear()
        self._jobs.clear()
        self._submitted.clear()

    def _receive(self, timeout: float) -> None:
        """Read what the worker sent within ``timeout`` [s]: frames, errors, its end."""
        if self._fallback is not None:
            return
        try:
            while self._conn.poll(timeout):
                kind, payload = self._conn.recv()
                timeout = 0.0
                if kind == "frame":
                    self._submitted.pop(payload.job_id, None)
                    if self._jobs.pop(payload.job_id, None) is not None:
                        self._done[payload.job_id] = payload
                elif kind == "error":
                    self._fail(f"the render worker failed on a job: {payload[1]}")
                    return
        except Exception as exc:  # EOF, a broken socket, an unreadable message
            self._fail(f"the render worker is gone ({exc!r})")

    def _fail(self, why: str) -> None:
        """Replace the worker by an in-process renderer; render what it still held."""
        if self._fallback is not None:
            return
        self.failures += 1
        log.error("%s: rendering in the sim's process from now on", why)
        self._stop_process(graceful=False)
        try:
            self._fallback, self._fallback_mirror = snapshot_renderer(self.camera)
        except Exception as exc:  # no renderer at all: the frames are lost, counted
            log.error("no in-process renderer either (%r): frames are lost", exc)
            self._fallback = FrameRenderer(self.camera, _no_renderer)
        for job_id in sorted(self._jobs):
            self._render_here(self._jobs[job_id])
        self._jobs.clear()
        self._submitted.clear()

    def _render_here(self, job: RenderJob) -> None:
        """Render ``job`` in this process (after a failure); a job that cannot be
        rendered loses its frame (``lost``) instead of stopping the sim's loop."""
        try:
            self._done[job.job_id] = self._fallback.render(job)
        except Exception as exc:
            self.lost += 1
            log.error("frame of step %d lost: %r", job.step, exc)

    def _stop_process(self, graceful: bool = True) -> None:
        """End the worker: ask it to stop (``graceful``) or kill it (it failed or is
        stuck; a stopped process ignores everything but SIGKILL). Never raises: a
        worker slow to exit (EGL teardown under load) is logged and left to the OS."""
        if graceful:
            try:
                self._conn.send(None)
            except OSError:
                pass
        self._conn.close()  # a worker blocked sending a frame gets EPIPE and ends
        if graceful:
            try:
                self._proc.wait(2.0)
                return
            except subprocess.TimeoutExpired:
                pass
        self._proc.kill()
        try:
            self._proc.wait(KILL_WAIT_S)
        except subprocess.TimeoutExpired:
            log.error("render worker %d still exiting %.0f s after SIGKILL",
                      self._proc.pid, KILL_WAIT_S)

    def close(self) -> None:
        """Stop the worker (or close the fallback's mirror)."""
        if self._closed:
            return
        self._closed = True
        if self._fallback is None:
            self._stop_process()
        elif self._fallback_mirror is not None:
            self._fallback_mirror.close()
            self._fallback_mirror = None


def _no_renderer(job: RenderJob) -> np.ndarray:
    raise RenderWorkerError("no renderer could be loaded in the sim's process")


def main(argv: list[str] | None = None) -> int:
    """``python -m services.sim.render_worker FD``: serve the render jobs of the sim at
    the other end of the socket ``FD`` (started by :class:`RenderWorker`)."""
    args = sys.argv[1:] if argv is None else argv
    conn = Connection(int(args[0]))
    try:
        camera = conn.recv()
    except (EOFError, OSError):
        return 1
    _worker_main(conn, camera)
    return 0


if __name__ == "__main__":
    # run the module's own copy, so that what it pickles names services.sim.render_worker
    from services.sim.render_worker import main as _main

    sys.exit(_main())
