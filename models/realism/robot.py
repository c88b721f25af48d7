"""Robot part of the realism profile (issue 13, item 2).

Owner: the sim's arm dynamics (flexible joints, friction, perturbed inertial
parameters) and the controller's inner loop and friction compensation. Each field's
source or reason is in docs/models.md ("Realism profile: robot and object physics").

Joint friction (``JointFriction``) is the static model viscous + smoothed Coulomb per
joint, tau_f = F_c tanh(qd / v_s) + F_v qd [N m]. The sim's true friction is
``RobotRealism.true_friction()``; the controller compensates ``nominal_friction()``,
which is the true one scaled by ``1 - friction_model_error`` (an identification that
under-estimates friction by that fraction, the safe side: over-compensated Coulomb
friction drives limit cycles, over-compensated viscous friction removes damping).

Inertial mismatch (``inertia_mismatch``) draws per episode the multipliers of the masses
and principal inertias and the offsets of the centres of mass (COM) of the arm links,
the hand and the camera. A COM offset is a vector [m] in the body's URDF inertial frame,
whose axes are those of the link frame (the URDF writes ``rpy="0 0 0"``): per axis
U(-1, 1) x ``link_com_offset_m`` for links 1-7, and U(-1, 1) x
``hand_camera_com_fraction`` x the nominal distance of the body's COM from the flange
(frame e, ``flange_com_distance_m``) for the hand and the camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache
from typing import ClassVar

import numpy as np

from models.robot_description import build_description
from models.rotations import rot_x, rot_y, rot_z

N_JOINTS = 7
_ONES7: tuple[float, ...] = (1.0,) * N_JOINTS
Vector3 = tuple[float, float, float]
_ZERO3: Vector3 = (0.0, 0.0, 0.0)


@cache
def flange_com_distance_m(link: str) -> float:
    """Distance [m] of the nominal COM of a body fixed to link 7 (URDF ``hand`` or
    ``camera``) from the origin of the flange frame e (Table A.1 rows 7->e, 7->h, 7->c)."""
    desc = build_description()
    joint = next((j for j in desc.joints if j.child == link), None)
    if joint is None or joint.parent != "iiwa_link_7" or joint.kind != "fixed":
        raise ValueError(f"{link!r} is not a body fixed to iiwa_link_7")
    body = desc.link(link).body
    if body is None:
        raise ValueError(f"{link!r} has no inertial body")
    roll, pitch, yaw = joint.rpy  # URDF: R = Rz(yaw) Ry(pitch) Rx(roll)
    rotation = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
    com_in_link7 = np.asarray(joint.xyz) + rotation @ np.asarray(body.com)
    return float(np.linalg.norm(com_in_link7 - np.asarray(desc.joint("flange_joint").xyz)))


@dataclass(frozen=True)
class JointFriction:
    """Viscous + smoothed Coulomb friction of the 7 joints (module docstring)."""

    coulomb: tuple[float, ...]  # F_c [N m]
    viscous: tuple[float, ...]  # F_v [N m s/rad]
    velocity_scale: float  # v_s of tanh(qd / v_s) [rad/s]

    def __post_init__(self) -> None:
        fc, fv = np.asarray(self.coulomb, float), np.asarray(self.viscous, float)
        if fc.shape != (N_JOINTS,) or fv.shape != (N_JOINTS,):
            raise ValueError(f"friction needs 7 Coulomb and 7 viscous values, got "
                             f"{fc.shape}, {fv.shape}")
        if not (np.all(np.isfinite(fc)) and np.all(np.isfinite(fv))
                and np.all(fc >= 0.0) and np.all(fv >= 0.0)):
            raise ValueError(f"friction coefficients must be finite and >= 0: {fc}, {fv}")
        if not (np.isfinite(self.velocity_scale) and self.velocity_scale > 0.0):
            raise ValueError(f"velocity_scale must be > 0, got {self.velocity_scale}")

    def torque(self, velocity: np.ndarray) -> np.ndarray:
        """tau_f(qd) [N m]: the torque friction takes away, same sign as ``velocity``
        [rad/s] (apply ``-torque``); zero at rest, odd, smooth."""
        v = np.asarray(velocity, dtype=float)
        return (np.asarray(self.coulomb) * np.tanh(v / self.velocity_scale)
                + np.asarray(self.viscous) * v)

    def slope_at_rest(self) -> np.ndarray:
        """d tau_f / d qd at qd = 0 (the steepest point) [N m s/rad]."""
        return np.asarray(self.coulomb) / self.velocity_scale + np.asarray(self.viscous)

    def scaled(self, factor: float) -> JointFriction:
        """The same model with both coefficients times ``factor`` (same v_s)."""
        return JointFriction(tuple(float(c) * factor for c in self.coulomb),
                             tuple(float(v) * factor for v in self.viscous),
                             self.velocity_scale)


@dataclass(frozen=True)
class RobotDraw:
    """Per-episode robot values (multipliers of the nominal model)."""

    hand_mass_scale: float = 1.0  # [-] mass and inertia of the SDH2 body (URDF 'hand')
    camera_mass_scale: float = 1.0  # [-] mass and inertia of the camera (URDF 'camera')
    link_mass_scales: tuple[float, ...] = _ONES7  # [-] iiwa links 1..7
    link_inertia_scales: tuple[float, ...] = _ONES7  # [-] principal moments, links 1..7
    # [m] COM offsets, each in its body's URDF inertial frame (axes of the link frame)
    link_com_offsets_m: tuple[Vector3, ...] = (_ZERO3,) * N_JOINTS  # iiwa links 1..7
    hand_com_offset_m: Vector3 = _ZERO3  # the SDH2 body (URDF 'hand')
    camera_com_offset_m: Vector3 = _ZERO3  # the camera (URDF 'camera')


@dataclass(frozen=True)
class RobotRealism:
    """Switches and values of the robot effects."""

    SWITCHES: ClassVar[tuple[str, ...]] = ("flexible_joints", "friction",
                                           "friction_compensation", "inertia_mismatch")

    flexible_joints: bool = True  # (2.15)-(2.18) in the sim, (2.19) in the controller
    friction: bool = True  # viscous + Coulomb joint friction in the sim
    friction_compensation: bool = True  # the controller compensates its friction model
    inertia_mismatch: bool = True  # sim's masses/inertias/COMs differ from the controller's

    hand_camera_scale_range: tuple[float, float] = (0.8, 1.2)  # [-] +-10..20 %
    link_scale_range: tuple[float, float] = (0.95, 1.05)  # [-] +-5 % (CHOSEN)
    link_com_offset_m: float = 0.005  # [m] per axis, links 1-7 (CHOSEN)
    # [-] per axis, of the COM's distance from the flange: hand, camera (issue 13, 20 %)
    hand_camera_com_fraction: float = 0.2
    # CHOSEN (docs/models.md): 1 % of the rated torque (Table A.8 before 0.4) as Coulomb
    # friction [N m] and the same number per rad/s as viscous friction [N m s/rad]
    friction_coulomb: tuple[float, ...] = field(
        default=(3.2, 3.2, 1.76, 1.76, 1.1, 0.4, 0.4))
    friction_viscous: tuple[float, ...] = field(
        default=(3.2, 3.2, 1.76, 1.76, 1.1, 0.4, 0.4))
    friction_velocity_scale: float = 0.02  # [rad/s] v_s of the smooth Coulomb term
    friction_model_error: float = 0.2  # [-] nominal = (1 - error) x true (CHOSEN)

    def true_friction(self) -> JointFriction:
        """The sim's joint friction (whether it acts is ``friction``)."""
        return JointFriction(self.friction_coulomb, self.friction_viscous,
                             self.friction_velocity_scale)

    def nominal_friction(self) -> JointFriction:
        """The controller's friction model: the true one times 1 - friction_model_error."""
        return self.true_friction().scaled(1.0 - self.friction_model_error)

    def draw(self, rng: np.random.Generator) -> RobotDraw:
        """This episode's robot values (neutral for the effects that are off)."""
        hand, cam = (float(v) for v in rng.uniform(*self.hand_camera_scale_range, size=2))
        links = rng.uniform(*self.link_scale_range, size=(2, N_JOINTS))
        # drawn after the scales, so that a seed's scales are those of before the COMs
        link_com = rng.uniform(-1.0, 1.0, size=(N_JOINTS, 3)) * self.link_com_offset_m
        body_com = rng.uniform(-1.0, 1.0, size=(2, 3)) * self.hand_camera_com_fraction
        if not self.inertia_mismatch:
            return RobotDraw()
        hand_com = body_com[0] * flange_com_distance_m("hand")
        camera_com = body_com[1] * flange_com_distance_m("camera")
        return RobotDraw(hand_mass_scale=hand, camera_mass_scale=cam,
                         link_mass_scales=tuple(float(v) for v in links[0]),
                         link_inertia_scales=tuple(float(v) for v in links[1]),
                         link_com_offsets_m=tuple(_vector3(v) for v in link_com),
                         hand_com_offset_m=_vector3(hand_com),
                         camera_com_offset_m=_vector3(camera_com))


def _vector3(v: np.ndarray) -> Vector3:
    return (float(v[0]), float(v[1]), float(v[2]))
