"""The simulation node: ``SimCore`` on the Zenoh bus, in lockstep or real time.

Every step k (sim time t_k = k * 1 ms) the node publishes the joint state stamped t_k,
then (``lockstep``) waits until the controller's torque command for step k has arrived
or a wall-clock deadline has passed (a miss: the last command is held), or
(``realtime``) sleeps until the wall clock reaches t_k and takes the newest command.
The controller learns k from the stamp: k = round(stamp / 1 ms).

Images are rendered at the camera rate (sim time) and stamped with the exposure time;
the clock and the truth go out at their own rates. With camera effects of the realism
profile on (``SimCore.config.realism.camera``, :mod:`services.sim.camera_sensor`), the
render at step k is the *mid-exposure* image (its ``exposure_stamp`` is t_k): it is
blurred by the camera's twist (from the camera poses at steps k-1 and k) over the
exposure time, distorted by the lens, lit with the episode's lighting gain and given
shot and read noise from a generator seeded by the episode seed and k. With
``latency`` on the finished image waits in a queue and goes out at the first step at
or after t_k + T_e / 2 + delivery latency (exposure end plus readout and transfer), in
step counts, so lockstep runs stay deterministic; a reset drops the queued frames.
With ``render_worker`` (the service's choice in realtime) the frames are rendered off
the physics loop (:mod:`services.sim.render_worker`): at step k the node hands a
snapshot of the scene to a render worker process and steps on; at the frame's release
step it takes the frame, in lockstep waiting for it if it is not ready (the wait is
counted, ``render_wait_us``), in realtime publishing it when it arrives (``frames_late``
when that is after its release step) and leaving out an exposure that finds the worker
still busy (``frames_skipped_render_busy``). The frame is the same, pixel for pixel, as
one rendered in the loop (``render_worker=False``, the TinyRenderer backend, or a worker
that failed: ``render_worker_failures`` this episode, ``render_worker_alive`` 0 from
then on; a frame that could not be rendered at all: ``frames_lost_render``). The service
uses the worker in realtime, where a frame rendered in the loop stalls the 1 kHz step
for its whole render, and not in lockstep, where on a 2-core machine it gains nothing
(the other core is busy with the rest of the stack) and measured 8 % slower.
In the deterministic lockstep (``sync``, issue 19, :mod:`common.sync`) each joint state
carries the episode and the count of frames released so far, each image its episode,
number and release stamp; the hand's set-point is the one carried by the step's torque
command (never one that happened to arrive on ``controller/finger_velocity``); after the
first reset the wait for a step's torque is long (the controller waits for the planner,
which may be solving a plan), and a state whose torque has not come within
``REPUBLISH_S`` goes out again (a restarted controller never saw it; the synchronised
consumers skip a repeated stamp), counted as ``states_republished``; the launcher's
``launch/halt`` stops the stepping at the episode's end (until the next reset), so that
every service's figures stand still, and the sim does not step before the first reset.
Resets arrive through a queryable and are carried out by the loop thread between two
steps (PyBullet is single-threaded).
All PyBullet work happens on the loop thread; Zenoh callbacks only hand data over.

Injected faults (``--fault``, :mod:`common.faults`), judged at the sim time of the
frame: ``drop[:p]@t0-t1`` leaves out a fraction p of the camera frames (not even
rendered; an accumulator picks them, so p = 0.5 drops every second frame, the same in
every run), counted as ``frames_dropped_fault``; ``occlude@t0-t1`` paints the bounding
box of the object (its two boxes, which hold the markers, projected with the camera
model and the true pose) in a flat grey, counted as ``frames_occluded_fault``.

The safety monitor's events (``services.sim.safety``) go out on ``sim/unsafe`` as they
begin, stamped with their sim time and the episode. The core's and the node's counters
are the current episode's (zeroed at each reset), the bus' decode counters the
process'.

The control link (``link``, :mod:`common.bus.control_link`): the state goes out there, then
on the bus at ``bus_state_rate``; torques come from both (``torque_link_...`` counted).

Malformed commands (undecodable bytes, a wrong type or schema version) are dropped and
counted by the bus; the heartbeat carries them per topic and reason
(``torque_decode_errors``, ``torque_decode_errors_<reason>``, ``torque_received``,
``torque_gaps``, ``torque_callback_errors``, the same for ``finger_velocity``) and
the undecodable or failed reset queries (``reset_request_errors``).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque

import numpy as np

from common.bus import BusLike
from common.convert import matrix_from_pose, pose_from_matrix
from common.faults import Fault, FractionPicker, active
from common.lateness import LatenessHistogram
from common.node import Heartbeat, subscription_counters
from common.recording import Recorder
from models import grasp_object
from models.params import TIME_STEP
from schemas import topics
from schemas.envelope import Envelope
from schemas.image import CameraImage
from schemas.perception import Contact, GroundTruth, UnsafeEvent
from schemas.robot import Clock, FingerVelocityCommand, JointState, JointTorqueCommand
from schemas.system import EpisodeResetReply, EpisodeResetRequest, SimHalt, Status
from schemas.topics import reliable
from services.sim.camera import SceneSnapshot
from services.sim.camera_sensor import CameraMotion, camera_twist
from services.sim.core import CommandError, SimCore, SimError, start_configuration
from services.sim.node_config import REPUBLISH_S, NodeConfig, every
from services.sim.render_worker import (
    InlineRenderer,
    RenderedFrame,
    RenderJob,
    RenderWorker,
)
from services.sim.safety import safety_peak_counters
from services.sim.scene_log import SimSceneLog
from services.sim.support_motion import ground_truth_motion

log = logging.getLogger(__name__)

#: the object's box corners [m] in the object frame (the markers lie on the base)
_OBJECT_CORNERS = np.array([
    np.asarray(p.centre) + np.asarray(p.half_extents) * np.array([sx, sy, sz])
    for p in grasp_object.BOX_PARTS for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])


class SimNode:
    """Publishes the cell's state, takes commands and resets, runs the clock."""

    def __init__(self, bus: BusLike, core: SimCore, config: NodeConfig | None = None,
                 recorder: Recorder | None = None, faults: list[Fault] | None = None,
                 link: BusLike | None = None) -> None:
        self.bus = bus
        self.core = core
        self.config = config or NodeConfig()
        self.faults = list(faults or [])
        self._drop_pick = FractionPicker()  # which frames the drop fault takes
        self.rec = recorder or Recorder("sim", None, "")
        self._scene_log = SimSceneLog(self.rec, core, every(self.config.record_rate))
        if self.rec.enabled:
            self._scene_log.log_static()
        # the deterministic lockstep takes every state, clock and truth: never dropped
        # under congestion (the sim waits for the controller's answer anyway; a dropped
        # state was a counted loss, ``joint_state_gaps``, a dropped truth would move the
        # evaluation's samples)
        lossless = reliable if self.config.sync else (lambda topic: topic)
        self._pub_state = bus.publisher(lossless(topics.JOINT_STATE))
        #: the controller's direct link (common.bus.control_link): the state goes out
        #: there first, torques come in there as from the bus
        self._link_state = link and link.publisher(lossless(topics.JOINT_STATE))
        self._sub_torque_link = link and link.subscribe(topics.TORQUE, self._on_torque)
        self._pub_image = bus.publisher(topics.IMAGE)
        self._pub_clock = bus.publisher(lossless(topics.CLOCK))
        self._pub_truth = bus.publisher(lossless(topics.TRUTH))
        self._pub_unsafe = bus.publisher(topics.UNSAFE)
        self.heartbeat = Heartbeat(bus, "sim", self.status, lambda: self.core.time,
                                   self.config.status_period)
        self._cond = threading.Condition()
        self._torque: JointTorqueCommand | None = None  # newest, guarded by _cond
        self._finger: FingerVelocityCommand | None = None
        self._resets: queue.Queue[tuple[EpisodeResetRequest, queue.Queue]] = queue.Queue()
        #: the episode's; ``ticks_fresh_torque`` counts steps driven by a torque command
        #: taken for that step (lockstep: the command for step k; realtime: one no older
        #: than the allowed lag), ``max_lateness_us`` the realtime loop's worst lag
        #: behind the wall clock (issue 15's ``realtime`` block of result.json)
        self.counters = {"deadline_misses": 0, "images": 0, "realtime_overruns": 0,
                         "frames_dropped_fault": 0, "frames_occluded_fault": 0,
                         "ticks_fresh_torque": 0, "max_lateness_us": 0,
                         "render_wait_us": 0, "frames_late": 0,
                         "frames_skipped_render_busy": 0, "render_worker_failures": 0,
                         "frames_lost_render": 0, "states_republished": 0}
        self.lateness = LatenessHistogram()  # realtime: the episode's tick lateness
        self._state_msg: JointState | None = None  # the newest joint state published
        self._sub_torque = bus.subscribe(topics.TORQUE, self._on_torque)
        self._sub_finger = bus.subscribe(topics.FINGER_VELOCITY, self._on_finger)
        self._qbl_reset = bus.queryable(topics.RESET, self._on_reset)
        #: sync: [s sim] the episode's last step (launch/halt), None: no halt; a
        #: synchronised sim waits for the first reset without stepping (what it would do
        #: before it lasts as long as the stack takes to start: wall-clock time)
        self._halt_at: float | None = core.time if self.config.sync else None
        self._sub_halt = (bus.subscribe(topics.LAUNCH_HALT, self._on_halt)
                          if self.config.sync else None)
        self._stop = threading.Event()
        self._cam_every = every(self.config.camera_rate)
        self._truth_every = every(self.config.truth_rate)
        self._clock_every = every(self.config.clock_rate)
        self._bus_state_every = every(self.config.bus_state_rate) or 1
        cam = core.config.realism.camera
        #: steps between a frame's render (mid-exposure) and its publication
        self._latency_steps = (math.ceil((cam.exposure_time / 2 + cam.delivery_latency)
                                         / TIME_STEP - 1e-9) if cam.latency else 0)
        #: frames on their way: (release step, job id, exposure time [s], H_0^c)
        self._frames: deque[tuple[int, int, float, np.ndarray]] = deque()
        self._cam_prev: tuple[int, np.ndarray] | None = None  # (step, H_0^c) before a frame
        self._job_id = 0
        self._renderer: RenderWorker | InlineRenderer
        if self.config.render_worker and core.world.renderer_backend == "egl" \
                and self._cam_every:
            self._renderer = RenderWorker(cam, stall_timeout=self.config.render_timeout)
        else:
            self._renderer = InlineRenderer(cam, lambda job: core.render())
        #: the renderer's failure and loss counts when the episode began
        self._render_base = (self._renderer.failures, self._renderer.lost)

    # ------------------------------------------------------------ recording
    # ------------------------------------------------------------ callbacks
    def _on_torque(self, _env: Envelope, msg: JointTorqueCommand) -> None:
        with self._cond:
            if self._torque is None or msg.step >= self._torque.step:
                self._torque = msg
            self._cond.notify_all()

    def _on_finger(self, _env: Envelope, msg: FingerVelocityCommand) -> None:
        with self._cond:
            self._finger = msg

    def _on_halt(self, _env: Envelope, msg: SimHalt) -> None:
        with self._cond:
            if msg.episode == self.core.counters["resets"]:
                self._halt_at = msg.t_halt
            self._cond.notify_all()

    @property
    def halted(self) -> bool:
        """sync: the episode reached its halt time; the sim steps no more until a reset."""
        return self._halt_at is not None and self.core.time >= self._halt_at - 1e-9

    def _on_reset(self, _env: Envelope, req: EpisodeResetRequest) -> EpisodeResetReply:
        answer: queue.Queue[EpisodeResetReply] = queue.Queue(maxsize=1)
        self._resets.put((req, answer))
        try:
            return answer.get(timeout=topics.RESET.timeout_s - 1.0)
        except queue.Empty:
            return EpisodeResetReply(ok=False, message="sim loop did not take the reset")

    # ------------------------------------------------------------ loop parts
    def _do_resets(self) -> bool:
        """Carry out the queued resets; True when there was one."""
        done = False
        while True:
            try:
                req, answer = self._resets.get_nowait()
            except queue.Empty:
                return done
            done = True
            try:
                q0 = (start_configuration(req.start_state) if req.start_state is not None
                      else np.asarray(req.q0, dtype=float))
                if req.pose_obj_in_base is not None:
                    H = matrix_from_pose(req.pose_obj_in_base)
                else:
                    H = grasp_object.random_object_pose(req.seed or 0)
                self.core.reset(q0, H, seed=req.seed or 0)
                self._drop_pick.reset()
                self._frames.clear()
                self._renderer.discard()
                self._cam_prev = None
                self.counters = dict.fromkeys(self.counters, 0)  # the episode's, as the core's
                self.lateness.reset()
                with self._cond:
                    self._halt_at = None
                self._render_base = (self._renderer.failures, self._renderer.lost)
                with self._cond:
                    self._torque = None
                    self._finger = None
                reply = EpisodeResetReply(ok=True, message="new episode",
                                          episode=self.core.counters["resets"])
            except SimError as exc:
                reply = EpisodeResetReply(ok=False, message=str(exc))
            answer.put(reply)

    def _publish_outputs(self) -> None:
        core, k, t = self.core, self.core.step_index, self.core.time
        s = core.arm_state()
        episode = core.counters["resets"]
        if self._cam_every and k % self._cam_every == 0 and not self._drop_frame(t):
            self._expose(k, t)
        self._release_frames(k)  # before the state: its count includes them
        self._state_msg = JointState(q=s.q, qd=s.qd, tau_measured=s.tau_measured,
                                     q_h=s.q_h, qd_h=s.qd_h, episode=episode,
                                     frames_released=self.counters["images"])
        if self._link_state is not None:  # the controller's copy first
            self._link_state.put(self._state_msg, stamp=t)
        if self._link_state is None or k % self._bus_state_every == 0:
            self._pub_state.put(self._state_msg, stamp=t)
        if self._clock_every and k % self._clock_every == 0:
            self._pub_clock.put(Clock(t=t, step=k, mode=self.config.mode, episode=episode),
                                stamp=t)
        if (self._cam_every and core.config.realism.camera.blur
                and (k + 1) % self._cam_every == 0):
            self._cam_prev = (k, core.world.transform_camera_to_base())
        if self.rec.enabled:
            self._scene_log.record_step()
        if self._truth_every and k % self._truth_every == 0:
            tr = core.truth()
            if self.rec.enabled:
                self.rec.transform("world/object_truth", tr.transform_object_to_base)
            self._pub_truth.put(GroundTruth(
                pose_obj_in_base=pose_from_matrix(tr.transform_object_to_base),
                pose_cam_in_base=pose_from_matrix(tr.transform_camera_to_base),
                contacts=[Contact(link=c.link, body="object", normal_force=max(0.0, c.normal_force),
                                  position=list(c.position)) for c in tr.contacts],
                episode=episode, **ground_truth_motion(tr)), stamp=t)

    def _publish_unsafe(self) -> None:
        """The safety monitor's new events, each stamped with the sim time it began."""
        for e in self.core.take_safety_events():
            self._pub_unsafe.put(UnsafeEvent(
                kind=e.kind, t_sim=max(0.0, e.t), where=e.where, value=e.value,
                limit=e.limit, episode=self.core.counters["resets"]), stamp=e.t)

    def _expose(self, k: int, t: float) -> None:
        """Hand the frame exposed at step k (sim time t [s]) to the renderer; in realtime
        an exposure that finds the worker still busy is left out (counted)."""
        core = self.core
        if self.config.mode == "realtime" and self._renderer.outstanding:
            self.counters["frames_skipped_render_busy"] += 1
            self._count_render_failures()
            return
        H_cam = core.world.transform_camera_to_base()
        occlude = None
        if active(self.faults, "occlude", t) is not None:
            H_co = np.linalg.inv(H_cam) @ core.world.transform_object_to_base()
            occlude = _OBJECT_CORNERS @ H_co[:3, :3].T + H_co[:3, 3]
        self._job_id += 1
        job = RenderJob(
            job_id=self._job_id, step=k,
            scene=(SceneSnapshot.capture(core.world.client)
                   if isinstance(self._renderer, RenderWorker) else None),
            transform_camera_to_base=H_cam, intrinsics=core.config.intrinsics(),
            motion=self._motion(k, H_cam),
            lighting_gain=core.episode_draw.camera.lighting_gain, seed=core.episode_draw.seed,
            occlude_points_camera=occlude)
        self._renderer.submit(job)
        self._count_render_failures()
        self._frames.append((k + self._latency_steps, self._job_id, t, H_cam))

    def _motion(self, k: int, H_now: np.ndarray) -> CameraMotion | None:
        """The camera's motion over the exposure at step k (from H_0^c at k-1 and k), or
        None when blur is off or the pose of step k-1 is not known."""
        core = self.core
        if not (core.config.realism.camera.blur and self._cam_prev is not None
                and self._cam_prev[0] == k - 1):
            return None
        v, omega = camera_twist(self._cam_prev[1], H_now, TIME_STEP)
        H_co = np.linalg.inv(H_now) @ core.world.transform_object_to_base()
        depth = float(np.clip(H_co[2, 3], 0.1, 5.0))  # [m] the object's, for the blur
        return CameraMotion(v=v, omega=omega, depth=depth)

    def _release_frames(self, k: int) -> None:
        """Publish the frames due at step k: lockstep waits for a frame not ready yet,
        realtime publishes it at the first step it is there."""
        lockstep = self.config.mode == "lockstep"
        while self._frames and self._frames[0][0] <= k:
            release, job_id, t_exp, H_cam = self._frames[0]
            t0 = time.monotonic()
            frame = self._renderer.take(job_id, self.config.render_timeout if lockstep else None)
            self.counters["render_wait_us"] += int((time.monotonic() - t0) * 1e6)
            self._count_render_failures()
            if frame is None:
                if lockstep:  # a renderer that lost the job: nothing to wait for
                    self._frames.popleft()
                    continue
                return  # realtime: not ready yet
            self._frames.popleft()
            if release < k:
                self.counters["frames_late"] += 1
            self._publish_frame(frame, t_exp, H_cam)

    def _count_render_failures(self) -> None:
        """The episode's worker failures and lost frames (noticed by any renderer call)."""
        failures0, lost0 = self._render_base
        self.counters["render_worker_failures"] = self._renderer.failures - failures0
        self.counters["frames_lost_render"] = self._renderer.lost - lost0

    def _publish_frame(self, frame: RenderedFrame, t_exposure: float,
                       transform_camera_to_base: np.ndarray) -> None:
        intr = self.core.config.intrinsics()
        if frame.occluded:
            self.counters["frames_occluded_fault"] += 1
        img = CameraImage.from_array(frame.pixels, encoding="bgr8", exposure_stamp=t_exposure,
                                     fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy,
                                     episode=self.core.counters["resets"],
                                     frame_index=self.counters["images"] + 1,
                                     release_stamp=self.core.time)
        self._pub_image.put(img, stamp=t_exposure)
        self.counters["images"] += 1
        if self.rec.enabled:
            self._scene_log.record_frame(t_exposure, transform_camera_to_base, frame.pixels)

    def _drop_frame(self, t: float) -> bool:
        """Whether the drop fault leaves out the frame at sim time t [s] (counted)."""
        fault = active(self.faults, "drop", t)
        if fault is None:
            return False
        if not self._drop_pick.hit(fault.fraction):
            return False
        self.counters["frames_dropped_fault"] += 1
        return True

    def _take_commands(self, wall_target: float) -> None:
        """Hand the newest commands to the core; in lockstep wait for step k's torque."""
        core, k = self.core, self.core.step_index
        lockstep = self.config.mode == "lockstep"
        deadline = time.monotonic() + self.config.torque_deadline(core.counters["resets"])
        resend = time.monotonic() + REPUBLISH_S
        with self._cond:
            if lockstep:
                while (self._torque is None or self._torque.step < k) and not self._stop.is_set():
                    now = time.monotonic()
                    left = deadline - now
                    if left <= 0:
                        self.counters["deadline_misses"] += 1
                        break
                    if self.config.sync and now >= resend and self._state_msg is not None:
                        # a controller (re)started after the state went out never saw it
                        for pub in (self._link_state, self._pub_state):
                            if pub is not None:
                                pub.put(self._state_msg, stamp=core.time)
                        self.counters["states_republished"] += 1
                        resend = now + REPUBLISH_S
                    self._cond.wait(min(left, REPUBLISH_S) if self.config.sync else left)
            torque, self._torque = self._torque, None
            finger, self._finger = self._finger, None
        if self.config.sync:  # the set-point of the step's own command, never a stray one
            finger = (FingerVelocityCommand(qd_h=torque.qd_h)
                      if torque is not None and torque.qd_h is not None else None)
        if torque is not None:
            # lockstep: the command must be for step k; realtime: the newest one that is
            # not older than the allowed lag counts for the current step.
            step = torque.step
            if not lockstep and step >= k - self.config.realtime_max_lag_steps:
                step = None
            try:
                core.command_torque(torque.tau, step)
                self.counters["ticks_fresh_torque"] += 1
            except CommandError as exc:
                log.debug("torque rejected: %s", exc)
        if finger is not None:
            try:
                core.command_fingers(finger.qd_h)
            except CommandError as exc:
                log.debug("finger command rejected: %s", exc)
        if not lockstep:
            lag = time.monotonic() - wall_target
            self.lateness.add(lag)
            self.counters["max_lateness_us"] = max(self.counters["max_lateness_us"],
                                                   int(lag * 1e6))
            if lag > TIME_STEP:
                self.counters["realtime_overruns"] += 1
            else:
                time.sleep(max(0.0, -lag))

    def status(self) -> Status:
        """The heartbeat: core and node counters, the command keys' decode counters."""
        counters = {**self.core.counters, **self.counters, **self.lateness.counters(),
                    **{f"unsafe_{k}": n for k, n in self.core.safety.counts.items()},
                    **safety_peak_counters(self.core.safety.peaks)}
        for name, sub in (("torque", self._sub_torque), ("finger_velocity", self._sub_finger),
                          ("torque_link", self._sub_torque_link)):
            if sub is not None:
                counters.update(subscription_counters(sub.counters, f"{name}_"))
        counters["reset_request_errors"] = self._qbl_reset.errors
        counters["render_worker_alive"] = int(bool(getattr(self._renderer, "alive", True)))
        state = "degraded" if self.core.holding else "ok"
        msg = "holding: no torque commands" if self.core.holding else ""
        return Status(service="sim", state=state, message=msg, counters=counters)

    # ------------------------------------------------------------------ run
    def step_once(self, wall_target: float | None = None) -> None:
        """One cycle: resets, outputs of step k, commands for step k, physics step. The
        step of a reset is not late: the episode's wall clock starts there."""
        if self._do_resets():
            wall_target = None
        if self.halted:  # sync: the episode is over; wait for a reset
            self.heartbeat.beat()
            self._stop.wait(0.005)
            return
        self._publish_outputs()
        self._take_commands(time.monotonic() if wall_target is None else wall_target)
        self.core.step()
        self._publish_unsafe()
        self.heartbeat.beat()

    def run(self, max_steps: int | None = None) -> None:
        """Loop until ``stop()`` or ``max_steps`` steps (default ``config.max_steps``)."""
        if max_steps is None:
            max_steps = self.config.max_steps
        start_wall = time.monotonic()
        start_step = self.core.step_index
        resets = self.core.counters["resets"]
        n = 0
        while not self._stop.is_set() and (max_steps is None or n < max_steps):
            target = start_wall + (self.core.step_index - start_step) * TIME_STEP
            self.step_once(target)
            n += 1
            if self.core.counters["resets"] != resets:  # a new episode: re-anchor the clock
                resets = self.core.counters["resets"]
                start_wall, start_step = time.monotonic(), self.core.step_index
        self.heartbeat.beat(force=True)

    def stop(self) -> None:
        """Ask the loop to end after the current step."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()

    def close(self) -> None:
        """End the loop and the render worker (the core stays open: its owner closes it)."""
        self.stop()
        self._renderer.close()
