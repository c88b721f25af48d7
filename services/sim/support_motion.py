"""The moving support of a dynamic-grasping task (issue 17) in the sim: pure of the bus.

The support is PyBullet's mass-0 box under the object (``World``); a
:class:`models.motion.MotionTask` moves it in the base's x-y plane. The support is
carried rigidly by the task's displacement D(t) about the object's start point, as the
object would be: ``H_0^s(t) = D(t) @ H_0^s(0)``. It is a kinematic body: before each
physics step it is given the twist that carries it to its pose at the end of the step
(``World.move_support``; PyBullet moves a mass-0 base with its velocity), so that the
contact solver sees a moving surface and the object rides on it through the friction
contacts; the object is never placed by hand (an earlier study measured a slip of
0.20 mm at 5 cm/s, 0.90 mm at 10 cm/s and 1.0 mm / 0.22 deg on the turntable over the
task; ``tests/test_support_motion.py`` 0.22 mm after 2 s at 5 cm/s, 0.92 mm / 0.21 deg
after 1.5 s on the turntable at 0.10 m/s). Without the twist the support would slide
away under the object, which stays where it is.

The still task touches nothing: no PyBullet call is added to a still episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from common.convert import pose_from_matrix
from models.grasp_object import centre_of_mass
from models.motion import MotionTask
from models.params import TIME_STEP
from services.sim.world import World

__all__ = ["MotionTruth", "SupportMotion", "ground_truth_motion", "object_origin_twist"]

_OBJECT_COM_M = centre_of_mass()  # [m] in the object frame (PyBullet's base frame is it)


class MotionTruth(Protocol):
    """What :func:`ground_truth_motion` reads of ``services.sim.core.Truth``."""

    obj_linear_velocity: np.ndarray | None  # [m/s]
    obj_angular_velocity: np.ndarray | None  # [rad/s]
    transform_support_to_base: np.ndarray | None


@dataclass(frozen=True)
class SupportMotion:
    """The support's motion of one episode: its pose and twist at any sim time."""

    motion: MotionTask
    transform_support_to_base_start: np.ndarray  # H_0^s at t = 0
    start_xy: np.ndarray  # [m] the object's start point in the base's x-y (the turn's)

    @classmethod
    def at_reset(cls, motion: MotionTask, transform_support_to_base: np.ndarray,
                 transform_object_to_base: np.ndarray) -> SupportMotion:
        """The motion of a support and an object placed at these poses at t = 0."""
        return cls(motion, np.array(transform_support_to_base, dtype=float),
                   np.array(transform_object_to_base, dtype=float)[:2, 3].copy())

    @property
    def moving(self) -> bool:
        """False for the still task (nothing to drive)."""
        return self.motion.kind != "still"

    def transform_support_to_base(self, t: float) -> np.ndarray:
        """H_0^s(t) = D(t) @ H_0^s(0) at sim time t [s]."""
        return self.motion.displacement(t, self.start_xy) @ self.transform_support_to_base_start

    def twist(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The support's twist at t: (velocity [m/s] of its origin, angular velocity
        [rad/s]), base frame. D(t) turns about the object's current start point
        ``start_xy + offset(t)``, which moves at the task's velocity."""
        d, _ = self.motion.offset(t)
        v_xy, yaw_rate = self.motion.velocity(t)
        arm = self.transform_support_to_base(t)[:2, 3] - (self.start_xy + d)  # [m]
        linear = np.array([v_xy[0] - yaw_rate * arm[1], v_xy[1] + yaw_rate * arm[0], 0.0])
        return linear, np.array([0.0, 0.0, yaw_rate])

    def step_twist(self, t: float, dt: float = TIME_STEP) -> tuple[np.ndarray, np.ndarray]:
        """The constant twist that carries the support from its pose at t to its pose at
        t + dt: (velocity [m/s] of its origin, angular velocity [rad/s]), base frame."""
        p0 = self.transform_support_to_base(t)[:3, 3]
        p1 = self.transform_support_to_base(t + dt)[:3, 3]
        turn = self.motion.offset(t + dt)[1] - self.motion.offset(t)[1]  # [rad]
        return (p1 - p0) / dt, np.array([0.0, 0.0, turn / dt])

    def drive(self, world: World, t: float, dt: float = TIME_STEP) -> None:
        """Before the physics step from t to t + dt [s]: the support at its pose at t
        with the twist that carries it to its pose at t + dt (nothing for the still
        task). PyBullet integrates a mass-0 base with its velocity in the step, so after
        it the support is at its pose at t + dt (measured); the pose set here only
        re-anchors it on the path (a setting of the pose at t + dt ended a step ahead)."""
        if not self.moving:
            return
        linear, angular = self.step_twist(t, dt)
        world.move_support(self.transform_support_to_base(t), linear, angular)


def object_origin_twist(world: World) -> tuple[np.ndarray, np.ndarray]:
    """The object's twist from PyBullet: (velocity [m/s] of the object frame's origin,
    angular velocity [rad/s]), base frame (PyBullet gives its COM's velocity)."""
    v_com, omega = world.object_velocity()
    H = world.transform_object_to_base()
    return v_com - np.cross(omega, H[:3, :3] @ _OBJECT_COM_M), omega


def ground_truth_motion(truth: MotionTruth) -> dict[str, Any]:
    """The ``GroundTruth`` fields of a moving task (the object's twist, the support's
    pose); none for the still task, whose message stays as before."""
    if truth.transform_support_to_base is None:
        return {}
    return {"obj_linear_velocity": truth.obj_linear_velocity,
            "obj_angular_velocity": truth.obj_angular_velocity,
            "pose_support_in_base": pose_from_matrix(truth.transform_support_to_base)}
