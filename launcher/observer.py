"""The observer: what the launcher watches on the bus, and what it records of it.

It keeps the newest status of each service, estimate, joint state and the sim's truth
(truth only for evaluation, never fed back into the loop), logs of them for the
evaluation, the plans and online updates, and the unsafe events of the sim's safety
monitor (``services/sim/safety.py``, from the physics' truth). With a recorder it logs
the timeline of Kalman measurements and trajectory updates (as Fig. 6.13), the torques
against their limits, the unsafe events and the image-bounds margin (4.36) of the
estimated object.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import rerun as rr

from common.bus import Bus
from common.convert import matrix_from_pose
from common.recording import Recorder
from models.camera import image_margin, project
from models.params import CAMERA, LIMITS
from models.prediction import turned_travel
from models.robot import Robot
from schemas import topics

#: [s sim] the evaluation logs keep one entry per this period: the first message at or
#: after each multiple of it (a grid fixed in sim time, so that the same run logs the
#: same samples however its messages were timed)
LOG_PERIOD = 0.05
#: [s] the predicted path of a moving object drawn in the recording
PREDICTION_HORIZON_S = 2.0


def on_new_log_tick(log_: list, stamp: float) -> bool:
    """Whether a message stamped ``stamp`` [s sim] starts a new LOG_PERIOD tick of
    ``log_`` (entries (stamp, ...), oldest first)."""
    if not log_:
        return True
    return math.floor(stamp / LOG_PERIOD + 1e-6) > math.floor(log_[-1][0] / LOG_PERIOD + 1e-6)


@dataclass
class Observer:
    """What the launcher watches on the bus (truth only for evaluation, never fed back)."""

    statuses: dict[str, object] = field(default_factory=dict)
    estimate: tuple[float, bool, object] | None = None  # (stamp, valid, msg)
    state: tuple[float, object] | None = None
    truth: tuple[float, object] | None = None
    first_truth: object | None = None
    measurements: list[float] = field(default_factory=list)  # stamps of vision poses
    traj_updates: list[tuple[float, object]] = field(default_factory=list)
    plans: list[object] = field(default_factory=list)
    estimate_log: list[tuple[float, np.ndarray]] = field(default_factory=list)
    truth_log: list[tuple[float, np.ndarray]] = field(default_factory=list)
    state_log: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)
    #: a moving object's estimates (issue 17): (stamp, v [m/s], w [rad/s], turn rate
    #: [rad/s], 0 at constant velocity) on the ticks of ``estimate_log``
    velocity_log: list[tuple[float, np.ndarray, np.ndarray, float]] = field(
        default_factory=list)
    unsafe_events: list[tuple[float, object]] = field(default_factory=list)  # (stamp, msg)
    episode: int | None = None  # the sim's episode being judged (None: any)
    rec: Recorder | None = None
    robot: Robot | None = None  # for the image-bounds margin in the recording
    lock: threading.Lock = field(default_factory=threading.Lock)
    #: deterministic lockstep (issue 19): every estimate (stamp, valid, msg) in order,
    #: for the launcher to decide on one by one, and the recent joint states by stamp
    ordered: bool = False
    estimate_queue: deque = field(default_factory=deque)
    state_history: deque = field(default_factory=lambda: deque(maxlen=4000))
    arrived: threading.Condition = field(default_factory=threading.Condition)
    status_wall: dict[str, float] = field(default_factory=dict)  # [s monotonic] arrival
    #: ordered mode: states, estimates and truths of an older sim episode are dropped
    min_episode: int = 0

    def attach(self, bus: Bus) -> None:
        """Subscribe to the topics the launcher watches."""
        bus.subscribe(topics.STATUS, self._on_status)
        bus.subscribe(topics.OBJECT_POSE, self._on_estimate)
        bus.subscribe(topics.JOINT_STATE, self._on_state)
        bus.subscribe(topics.TRUTH, self._on_truth)
        bus.subscribe(topics.CAMERA_POSE, self._on_measurement)
        bus.subscribe(topics.PLAN, lambda env, m: self.plans.append(m))
        bus.subscribe(topics.UPDATE, self._on_update)
        if self.rec is not None:  # the commanded torque is only plotted
            bus.subscribe(topics.TORQUE, self._on_torque)
        bus.subscribe(topics.UNSAFE, self._on_unsafe)

    def _on_update(self, env, msg) -> None:
        with self.lock:
            self.traj_updates.append((env.stamp, msg))
        if self.rec is not None:
            self.rec.time(msg.valid_from)
            self.rec.scalars("plots/timeline/trajectory_update", 2.0)  # as Fig. 6.13

    def image_margin_px(self, H_obj_in_base: np.ndarray, q: np.ndarray) -> float | None:
        """Margin (4.36) of the estimated object origin's projection (3.5) to the image
        bounds at joints q [rad] [px, full resolution]; < 0 outside, None behind the
        camera or without a robot model."""
        if self.robot is None:
            return None
        H_c = self.robot.fk(np.asarray(q), "camera")
        p_c = H_c[:3, :3].T @ (H_obj_in_base[:3, 3] - H_c[:3, 3])
        if p_c[2] <= 0.0:
            return None
        return float(image_margin(project(p_c, CAMERA), LIMITS.image_min, LIMITS.image_max))

    def clear_episode(self, episode: int | None = None) -> None:
        """Forget what was seen before the reset that began the sim's ``episode`` (ordered
        mode: and drop what comes of an earlier one)."""
        with self.lock:
            self.episode = episode
            if episode is not None:
                self.min_episode = episode
            self.first_truth = None
            self.estimate = None
            self.estimate_queue.clear()
            self.state_history.clear()
            for log_ in (self.measurements, self.traj_updates, self.plans, self.estimate_log,
                         self.truth_log, self.state_log, self.velocity_log):
                log_.clear()
            self.unsafe_events[:] = [e for e in self.unsafe_events
                                     if episode is not None and e[1].episode == episode]

    def _on_measurement(self, env, msg) -> None:
        if msg.status == "ok":
            with self.lock:
                self.measurements.append(msg.image_stamp)
            if self.rec is not None:
                self.rec.time(msg.image_stamp)
                self.rec.scalars("plots/timeline/kalman_measurement", 1.0)  # as Fig. 6.13

    def _on_unsafe(self, env, msg) -> None:
        with self.lock:
            if self.episode is not None and msg.episode != self.episode:
                return  # an event of the episode before the reset
            self.unsafe_events.append((env.stamp, msg))
        if self.rec is not None:
            self.rec.time(msg.t_sim)
            self.rec.scalars(f"plots/unsafe/{msg.kind}", 1.0)

    def _on_torque(self, env, msg) -> None:
        tau = np.asarray(msg.tau)
        if self.rec is not None and msg.step % 10 == 0:  # 100 Hz of the 1 kHz commands
            self.rec.time(env.stamp)
            self.rec.scalars("plots/torque/tau_over_limit", tau / np.asarray(LIMITS.tau_max))

    def _on_status(self, _env, msg) -> None:
        with self.lock:
            self.statuses[msg.service] = msg
            self.status_wall[msg.service] = time.monotonic()

    def _old(self, msg) -> bool:
        """Ordered mode: a message of a sim episode before the one being observed."""
        return self.ordered and getattr(msg, "episode", self.min_episode) < self.min_episode

    def _on_estimate(self, env, msg) -> None:
        if self._old(msg):
            return
        if self.ordered:
            with self.arrived:
                self.estimate_queue.append((env.stamp, env.valid, msg))
                self.arrived.notify_all()
        with self.lock:
            self.estimate = (env.stamp, env.valid, msg)
            if env.valid and on_new_log_tick(self.estimate_log, env.stamp):
                H = matrix_from_pose(msg.pose_obj_in_base)
                self.estimate_log.append((env.stamp, H))
                if getattr(msg, "linear_velocity", None) is not None:
                    self._log_velocity(env.stamp, H, msg)
                if self.rec is not None:
                    self.rec.time(env.stamp)  # (vision and estimator log the poses)
                    margin = (None if self.state is None
                              else self.image_margin_px(H, np.asarray(self.state[1].q)))
                    if margin is not None:
                        self.rec.scalars("plots/image_bounds_margin_px", margin)

    def _log_velocity(self, stamp: float, H: np.ndarray, msg) -> None:
        """A moving object's estimated twist, and its predicted path in the recording
        (the origin over the next ``PREDICTION_HORIZON_S``, at constant velocity or turn)."""
        v = np.asarray(msg.linear_velocity, dtype=float)
        w = np.asarray(msg.angular_velocity or (0.0, 0.0, 0.0), dtype=float)
        turn = float(getattr(msg, "turn_rate", None) or 0.0)  # [rad/s]
        self.velocity_log.append((stamp, v, w, turn))
        if self.rec is not None:
            path = [H[:3, 3] + turned_travel(v, turn, t)[0]
                    for t in np.linspace(0.0, PREDICTION_HORIZON_S, 11)]
            self.rec.time(stamp)
            self.rec.log("world/object/predicted_path", rr.LineStrips3D([path], radii=0.002))

    def log_replan(self, check, what: str) -> None:
        """A re-plan check of the plan lead (``launcher.replan.ReplanCheck``) in the
        recording: the plan's grasp-time aim and the newer one, and ``what`` was done."""
        if self.rec is None:
            return
        with self.lock:
            self.rec.time(check.stamp)
            self.rec.log("world/object/replan_aims", rr.Points3D(
                [check.aim_plan, check.aim_now], radii=0.006,
                colors=[[255, 160, 0], [0, 200, 80]]))
            self.rec.log("logs/launch/replan", rr.TextLog(
                f"plan lead check at {check.stamp:.2f} s: the aim at {check.t_grasp:.2f} s "
                f"moved {1e3 * check.shift_m:.1f} mm: {what}"))

    def _on_state(self, env, msg) -> None:
        if self._old(msg):
            return
        with self.lock:
            self.state = (env.stamp, msg)
            if self.ordered:
                self.state_history.append((env.stamp, msg))
            if on_new_log_tick(self.state_log, env.stamp):
                self.state_log.append((env.stamp, np.asarray(msg.q), np.asarray(msg.q_h)))

    def _on_truth(self, env, msg) -> None:
        if self._old(msg):
            return
        with self.lock:
            self.truth = (env.stamp, msg)
            if self.first_truth is None:
                self.first_truth = msg
            if on_new_log_tick(self.truth_log, env.stamp):
                self.truth_log.append((env.stamp, matrix_from_pose(msg.pose_obj_in_base)))

    def next_estimate(self, timeout: float) -> tuple[float, bool, object] | None:
        """The oldest estimate not yet taken (ordered mode), waiting up to ``timeout``
        [s wall]; None when none came."""
        with self.arrived:
            if not self.arrived.wait_for(lambda: bool(self.estimate_queue), timeout):
                return None
            return self.estimate_queue.popleft()

    def state_at(self, stamp: float, timeout: float = 10.0) -> object | None:
        """The joint state stamped ``stamp`` [s sim] (ordered mode), once one stamped at
        or after it has arrived (a state and an estimate of the same stamp come over two
        links); the newest before it when that one was lost; None after ``timeout`` [s
        wall] without a later state."""
        deadline = time.monotonic() + timeout
        while True:
            with self.lock:
                if self.state_history and self.state_history[-1][0] >= stamp - 1e-9:
                    for t, msg in reversed(self.state_history):
                        if t <= stamp + 1e-9:
                            return msg
                    return None
            if time.monotonic() > deadline:
                return None
            time.sleep(0.002)

    def sim_time(self) -> float:
        """[s] stamp of the newest joint state, -1 before the first."""
        with self.lock:
            return -1.0 if self.state is None else self.state[0]

    def rough_estimate_after(self, t_min: float) -> np.ndarray | None:
        """H_0^o of the newest estimate if it is a rough one (issue 14: invalid, flagged
        ``rough``) from an image exposed after ``t_min`` [s sim], else None. The
        estimator repeats a rough pose on every tick until its filter runs: an old one,
        already looked at from a view that then saw nothing usable, does not count."""
        rough = self.rough_after(t_min)
        return None if rough is None else rough[0]

    def rough_after(self, t_min: float) -> tuple[np.ndarray, float] | None:
        """:meth:`rough_estimate_after` with its image's stamp [s sim], read together."""
        with self.lock:
            if self.estimate is None:
                return None
            _, valid, msg = self.estimate
            image = getattr(msg, "measurement_stamp", None)
            if valid or not getattr(msg, "rough", False) or image is None or image <= t_min:
                return None
            return matrix_from_pose(msg.pose_obj_in_base), float(image)

    def valid_estimate_after(self, t_min: float) -> bool:
        """Whether the newest estimate is valid and stamped after ``t_min`` [s sim]."""
        with self.lock:
            return (self.estimate is not None and bool(self.estimate[1])
                    and self.estimate[0] > t_min)
