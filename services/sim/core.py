"""The simulation core: one robot cell, stepped one millisecond at a time.

Pure of any bus: ``SimCore`` owns the PyBullet ``World``, the SDH2 emulation, the
optional flexible joints, the command validation and the torque watchdog. The node
(``services.sim.node``) feeds it commands from Zenoh and publishes what it returns.

Watchdog (architecture "Failure is a state"): when no valid torque command arrived for
longer than ``watchdog_timeout`` [s, sim time], the arm is held where it is by a PD law
on top of the sim's own gravity torque, and ``holding`` is reported; the next valid
command resumes torque mode.

Robot and object realism (``SimConfig.realism``, issue 13; docs/models.md):

* ``robot.flexible_joints`` turns the motor-side model (2.15)-(2.18) on (as the older
  ``SimConfig.flexible_joints`` flag does);
* ``robot.friction``: viscous + smoothed Coulomb joint friction, on the motor side with
  flexible joints, else at the link (stepped implicitly, ``services.sim.friction``);
* ``robot.inertia_mismatch``: the episode's draw scales the masses and inertias of the
  arm links, the hand and the camera and moves their centres of mass (the robot body
  is rebuilt from a URDF with the episode's COMs, ``World.set_com_offsets``; the
  controller and the planner keep the nominal model); ``object.mass`` /
  ``object.friction``: the object's mass and lateral friction;
  ``object.marker_print``: the rendered markers at the episode's print positions
  (``World.set_marker_offsets``; the vision service keeps the nominal geometry).

Flexible joints and friction are fixed when the core is built; the per-episode values
follow ``config.realism`` at every ``reset`` (nominal ones when an effect is off).

Object motion (``SimConfig.motion``, issue 17; ``models.motion``): at every ``reset`` the
task is drawn for the episode's seed (``SimCore.motion``, its heading from the seed) and,
for a moving task, the reset pose is the *meeting* pose (where the object is at
``models.motion.T_MEET_S``, the grasp): the object starts at
``MotionTask.start_transform`` of it, and the support carries it there through real
contacts (``services.sim.support_motion``). The safety monitor then judges
``object_knocked`` in the support's frame, and the truth carries the object's twist and
the support's pose. The still task runs exactly as before.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models import grasp_object
from models.motion import MotionTask, episode_task, parse_motion
from models.params import HAND, LIMITS, SCENARIO, TAU_RATED, TIME_STEP, CameraIntrinsics
from models.realism import EpisodeDraw, Realism
from services.sim.friction import implicit_friction
from services.sim.safety import SafetyEvent, SafetyMonitor, StepTruth
from services.sim.sdh2 import SDH2Error, SDH2VelocityController
from services.sim.support_motion import SupportMotion, object_origin_twist
from services.sim.world import Contact, World

# A torque command beyond the rated torques TAU_RATED (Table A.8 / 0.4) is a bad
# command (rejected); within them, it is applied.
HOLD_KP = np.array([800.0, 800.0, 600.0, 600.0, 300.0, 200.0, 100.0])  # [N m/rad]
HOLD_KD = np.array([60.0, 60.0, 40.0, 40.0, 20.0, 12.0, 6.0])  # [N m s/rad]


class SimError(Exception):
    """Base error of the simulation service."""


class CommandError(SimError):
    """A command that is rejected (wrong length, NaN, beyond the rated limits)."""


@dataclass
class SimConfig:
    """Settings of one simulated cell."""

    watchdog_timeout: float = 0.05  # [s] sim time without torque command before holding
    flexible_joints: bool = False  # motor-side dynamics (2.15)-(2.17)
    camera_scale: float = 1.0  # image size relative to 1024 x 1024 (intrinsics scaled)
    renderer: str = "egl"  # "egl" (default: 2x faster, corners within 0.35 px) | "tiny"
    self_collision_every: int = 10  # [steps] self-collision check period (0: never)
    realism: Realism = field(default_factory=Realism.ideal)  # effects on (models.realism)
    motion: str = "still"  # the support's motion, a --motion spec (models.motion)

    def __post_init__(self) -> None:
        parse_motion(self.motion)  # a bad spec is a MotionError here, not at a reset
        # the profile's switch turns the motor-side model on; the older flag still does
        self.flexible_joints = bool(self.flexible_joints or self.realism.robot.flexible_joints)

    def intrinsics(self) -> CameraIntrinsics:
        from models.params import CAMERA

        return CAMERA if self.camera_scale == 1.0 else CAMERA.scaled(self.camera_scale)


@dataclass
class ArmState:
    """What the joint-state topic carries, as arrays."""

    q: np.ndarray  # [rad]
    qd: np.ndarray  # [rad/s]
    tau_measured: np.ndarray  # [N m]
    q_h: np.ndarray  # [rad]
    qd_h: np.ndarray  # [rad/s]


@dataclass
class Truth:
    """Ground truth for evaluation only."""

    transform_object_to_base: np.ndarray
    transform_camera_to_base: np.ndarray
    contacts: list[Contact]
    object_on_support: bool
    #: a moving task's (None when still): the object's twist (its origin's velocity),
    #: base frame, and the support's pose
    obj_linear_velocity: np.ndarray | None = None  # [m/s]
    obj_angular_velocity: np.ndarray | None = None  # [rad/s]
    transform_support_to_base: np.ndarray | None = None


def validate_torque(tau: np.ndarray | list[float]) -> np.ndarray:
    """7 finite torques within the rated limits, or ``CommandError``."""
    t = np.asarray(tau, dtype=float)
    if t.shape != (7,):
        raise CommandError(f"torque command needs 7 values, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise CommandError(f"torque command is not finite: {t}")
    over = np.abs(t) > TAU_RATED
    if np.any(over):
        raise CommandError(
            f"torque beyond rated limits at joints {np.flatnonzero(over) + 1}: {t[over]}")
    return t


def inertial_scales(draw: EpisodeDraw) -> dict[str, tuple[float, float]]:
    """(mass, inertia) multipliers per URDF link of the episode's robot draw (the hand's
    and the camera's mass scale applies to their inertia too)."""
    r = draw.robot
    out = {f"iiwa_link_{i + 1}": (float(m), float(j))
           for i, (m, j) in enumerate(zip(r.link_mass_scales, r.link_inertia_scales,
                                          strict=True))}
    out["hand"] = (r.hand_mass_scale, r.hand_mass_scale)
    out["camera"] = (r.camera_mass_scale, r.camera_mass_scale)
    return out


def com_offsets(draw: EpisodeDraw) -> dict[str, tuple[float, float, float]]:
    """COM offset [m] per URDF link (its inertial frame, link frame axes) of the
    episode's robot draw (``World.set_com_offsets``)."""
    r = draw.robot
    out = {f"iiwa_link_{i + 1}": tuple(map(float, v))
           for i, v in enumerate(r.link_com_offsets_m)}
    out["hand"] = tuple(map(float, r.hand_com_offset_m))
    out["camera"] = tuple(map(float, r.camera_com_offset_m))
    return out  # type: ignore[return-value]


def start_configuration(name: str) -> np.ndarray:
    """q0 of (6.1a) ('a') or (6.1b) ('b') [rad]."""
    if name == "a":
        return np.asarray(SCENARIO.q0_a, dtype=float)
    if name == "b":
        return np.asarray(SCENARIO.q0_b, dtype=float)
    raise SimError(f"unknown start state {name!r}; valid: 'a', 'b'")


@dataclass
class SimCore:
    """One cell: physics, hand emulation, watchdog, counters (of the current episode)."""

    config: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self) -> None:
        self.world = World(renderer=self.config.renderer)
        self.hand = SDH2VelocityController()
        robot = self.config.realism.robot
        self.friction = robot.true_friction() if robot.friction else None
        self.flex = None
        if self.config.flexible_joints:
            from services.sim.flexible import FlexibleJoints

            self.flex = FlexibleJoints(friction=self.friction)
        self.tau_friction = np.zeros(7)  # [N m] the friction torque of the last step
        self.counters: dict[str, int] = {
            "steps": 0, "torque_accepted": 0, "torque_rejected": 0, "torque_stale": 0,
            "finger_accepted": 0, "finger_rejected": 0, "watchdog_holds": 0, "resets": 0,
        }
        self.safety = SafetyMonitor()
        self.safety_events: list[SafetyEvent] = []  # not yet taken by the node
        self.step_index = 0
        self.episode_draw: EpisodeDraw = self.config.realism.draw_episode(0)
        self.reset(start_configuration("a"), grasp_object.random_object_pose(0))

    # ---------------------------------------------------------------- episodes
    @property
    def time(self) -> float:
        """Sim time [s] of the current step."""
        return self.step_index * TIME_STEP

    def reset(self, q0: np.ndarray, transform_object_to_base: np.ndarray,
              seed: int = 0) -> None:
        """Start an episode: arm at rest at q0 [rad], fingers at q_h,0, object placed;
        the realism profile's per-episode values drawn for ``seed`` (``episode_draw``),
        the support's motion too (``motion``). With a moving task the object's pose is
        the meeting pose, and the object starts at ``motion.start_transform`` of it."""
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (7,) or not np.all(np.isfinite(q0)):
            raise SimError(f"q0 must be 7 finite angles, got {q0}")
        if np.any(np.abs(q0) > np.asarray(LIMITS.q_max)):
            raise SimError(f"q0 outside the joint limits: {np.rad2deg(q0)} deg")
        self.episode_draw = draw = self.config.realism.draw_episode(seed)
        self.world.set_com_offsets(com_offsets(draw))  # rebuilds the robot if they change
        self.world.set_inertial_scales(inertial_scales(draw))
        self.world.set_object_scales(draw.object.mass_scale, draw.object.friction_scale)
        self.world.set_marker_offsets(draw.object.marker_offsets_m)
        self.motion: MotionTask = episode_task(self.config.motion, seed,
                                               np.asarray(transform_object_to_base))
        H_start = self.motion.start_transform(np.asarray(transform_object_to_base))
        self.world.reset(q0, np.asarray(HAND.q_h0), H_start)
        moving = self.motion.kind != "still"  # still: not one PyBullet call more
        self.support_motion = SupportMotion.at_reset(
            self.motion, self.world.support_transform() if moving else np.eye(4), H_start)
        self.hand.reset()
        if self.flex is not None:
            # start in the static equilibrium: motors deflected by K^-1 g(q0)
            self.flex.reset(q0, tau_s=self.world.gravity_torque(q0))
        self.step_index = 0
        self.tau_command = np.zeros(7)
        self.last_command_time = 0.0
        self.holding = False
        self.q_hold = q0.copy()
        self.tau_measured = np.zeros(7)
        self.tau_friction = np.zeros(7)
        self.safety.reset(self.world.transform_object_to_base(), self._support_pose())
        self.safety_events.clear()
        # the counters are the episode's (the warm-up before the first reset, with no
        # controller yet, is not); ``resets`` counts the episodes
        for name in self.counters:
            if name != "resets":
                self.counters[name] = 0
        self.counters["resets"] += 1

    # ---------------------------------------------------------------- commands
    def command_torque(self, tau: np.ndarray | list[float], step: int | None = None) -> None:
        """Take the controller's torque [N m] for ``step`` (default: the current one)."""
        if step is not None and step < self.step_index:
            self.counters["torque_stale"] += 1
            raise CommandError(f"stale torque command for step {step} at step {self.step_index}")
        try:
            t = validate_torque(tau)
        except CommandError:
            self.counters["torque_rejected"] += 1
            raise
        self.tau_command = t
        self.last_command_time = self.time
        self.counters["torque_accepted"] += 1
        self.holding = False

    def command_fingers(self, qd_h: np.ndarray | list[float]) -> None:
        """Take a finger velocity set-point [rad/s] (SDH2 mode 2, Sec. 5.2)."""
        try:
            self.hand.command(qd_h)
        except SDH2Error as exc:
            self.counters["finger_rejected"] += 1
            raise CommandError(str(exc)) from exc
        self.counters["finger_accepted"] += 1

    # ------------------------------------------------------------------- step
    def _watchdog_torque(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray | None:
        """Hold torque when the commands went stale, else None."""
        stale = self.time - self.last_command_time > self.config.watchdog_timeout + 1e-9
        if not stale:
            return None
        if not self.holding:
            self.holding = True
            self.q_hold = q.copy()
            self.counters["watchdog_holds"] += 1
        tau = self.world.gravity_torque(q) + HOLD_KP * (self.q_hold - q) - HOLD_KD * qd
        return np.clip(tau, -TAU_RATED, TAU_RATED)

    def step(self) -> None:
        """Advance the cell by one physics step of 1 ms."""
        q, qd = self.world.arm_state()
        hold = self._watchdog_torque(q, qd)
        tau_d = self.tau_command if hold is None else hold
        if self.flex is not None:
            tau_joint = self.flex.step(q, qd, tau_d, TIME_STEP)
            if self.friction is not None:
                self.tau_friction = self.flex.tau_friction.copy()
        elif self.friction is not None:
            inertia, bias = self.world.arm_dynamics(q, qd)
            self.tau_friction = implicit_friction(
                self.friction, qd, inertia, np.linalg.solve(inertia, tau_d - bias), TIME_STEP)
            tau_joint = tau_d - self.tau_friction
        else:
            tau_joint = tau_d
        self.world.set_arm_torque(tau_joint)
        self.tau_measured = np.asarray(tau_joint, dtype=float).copy()
        self.world.set_finger_velocity(self.hand.step(TIME_STEP))
        self.support_motion.drive(self.world, self.time, TIME_STEP)
        self.world.step()
        self._monitor(q, qd, tau_d)
        self.step_index += 1
        self.counters["steps"] += 1

    def _monitor(self, q: np.ndarray, qd: np.ndarray, tau_motor: np.ndarray) -> None:
        """Feed the safety monitor what this step did: the state it started from, the
        motor torque it was driven with, the contacts and the object pose after it."""
        w, every = self.world, self.config.self_collision_every
        truth = StepTruth(
            t=self.time, q=q, qd=qd,
            finger_motor_speed=float(np.max(np.abs(self.hand.velocity))),
            tau_motor=np.asarray(tau_motor, dtype=float),
            object_contacts=tuple((c.link, c.normal_force) for c in w.finger_contacts()),
            object_on_support=w.object_on_support(),
            support_links=w.support_contact_links(),
            self_collisions=(w.self_collisions() if every and self.step_index % every == 0
                             else None),
            transform_object_to_base=w.transform_object_to_base(),
            transform_support_to_base=self._support_pose())
        self.safety_events.extend(self.safety.step(truth))

    def _support_pose(self) -> np.ndarray | None:
        """H_0^s of a moving support, None for the still task (nothing read)."""
        return self.world.support_transform() if self.support_motion.moving else None

    def take_safety_events(self) -> list[SafetyEvent]:
        """The safety events since the last call (the node publishes them)."""
        out, self.safety_events = self.safety_events, []
        return out

    # ------------------------------------------------------------------ output
    def arm_state(self) -> ArmState:
        """Joint state of arm and hand at the current step."""
        q, qd = self.world.arm_state()
        q_h, qd_h = self.world.finger_state()
        return ArmState(q=q, qd=qd, tau_measured=self.tau_measured.copy(), q_h=q_h, qd_h=qd_h)

    def render(self) -> np.ndarray:
        """Camera image (BGR) at the current step."""
        return self.world.render(self.config.intrinsics())

    def truth(self) -> Truth:
        """Object pose, camera pose, contacts (a moving task's twist and support pose):
        for evaluation, never for the loop."""
        linear = angular = None
        if self.support_motion.moving:
            linear, angular = object_origin_twist(self.world)
        return Truth(
            transform_object_to_base=self.world.transform_object_to_base(),
            transform_camera_to_base=self.world.transform_camera_to_base(),
            contacts=self.world.finger_contacts(),
            object_on_support=self.world.object_on_support(),
            obj_linear_velocity=linear, obj_angular_velocity=angular,
            transform_support_to_base=self._support_pose(),
        )

    def close(self) -> None:
        """Release the physics client."""
        self.world.close()
