"""The PyBullet world: iiwa + SDH2 + camera, the support and the grasp object.

A thin, synchronous wrapper over one PyBullet client (``p.DIRECT``): it builds the
scene, applies arm torques and finger motor velocities, steps the physics (1 ms), and
reads back joint states, the object pose, finger-object contacts and camera images.
No bus, no clock policy: ``services.sim.core`` owns those.

Per-episode physics (the realism profile, issue 13): ``set_inertial_scales`` multiplies
the mass and the principal moments of inertia of arm links, hand and camera by the
episode's factors, ``set_object_scales`` the object's mass (and inertia) and lateral
friction; both restore the nominal values for a factor 1 and touch PyBullet only when a
factor changes (so a world that never leaves 1 runs exactly as without them).
``set_marker_offsets`` renders the markers where the episode's draw printed them
(``object.marker_print``): PyBullet cannot swap a body's visual, so the object body is
removed and created again around the episode's mesh (``object_assets``, one visual
shape per distinct print, cached), with the same collision boxes, dynamics and state.
``set_com_offsets`` moves the centres of mass of arm links, hand and camera
(``robot.inertia_mismatch``): PyBullet cannot move an inertial frame either, so the
robot body is loaded again from a URDF with the episode's COMs (``robot_assets``), with
the same joint state, inertial scales and finger command.

Physics choices: arm joints are in torque mode (PyBullet's default velocity motors are
switched off with zero force), link damping is zero so the sim's rigid-body dynamics
equal the model's (``models.robot``), URDF joint limits are enforced by PyBullet's
joint-limit constraints. Fingers are velocity motors with bounded torque (the SDH2
emulation), parked joints are position motors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from models import grasp_object as obj
from models.params import GRAVITY, TIME_STEP, CameraIntrinsics
from models.robot_description import ARM_JOINTS, FINGER_JOINTS, FINGERTIP_LINKS
from models.urdf import urdf_path
from services.sim.camera import Backend, Renderer
from services.sim.object_assets import is_nominal_print, write_assets, write_print_assets
from services.sim.own_model import OwnArmModel
from services.sim.robot_assets import (
    COM_LINKS,
    ComOffsets,
    com_offsets_key,
    com_urdf_path,
    episode_description,
)
from services.sim.sdh2 import ACTIVE_JOINTS, MAX_TORQUE, PARKED_POSITIONS

SUPPORT_HALF_EXTENTS = (0.15, 0.01, 0.15)  # [m] in the object frame (x_o, y_o, z_o)
#: URDF links whose inertial parameters (mass, inertia, COM) the realism profile perturbs
INERTIAL_LINKS = COM_LINKS


def _pose_to_matrix(position, quat_xyzw) -> np.ndarray:
    H = np.eye(4)
    # PyBullet's own conversion (row-major 3 x 3): ~50x cheaper than SciPy's Rotation,
    # and this runs several times per 1 ms step (truth, camera, safety monitor)
    H[:3, :3] = np.reshape(pb.getMatrixFromQuaternion(quat_xyzw), (3, 3))
    H[:3, 3] = position
    return H


def _matrix_to_pose(H: np.ndarray) -> tuple[list[float], list[float]]:
    return list(map(float, H[:3, 3])), list(map(float, Rotation.from_matrix(H[:3, :3]).as_quat()))


@dataclass(frozen=True)
class Contact:
    """One finger-object contact point."""

    link: str
    normal_force: float  # [N]
    position: tuple[float, float, float]  # [m] on the object, base frame


class World:
    """One PyBullet scene (DIRECT mode) with the robot, the support and the object."""

    def __init__(self, renderer: Backend = "egl") -> None:
        self.client = pb.connect(pb.DIRECT)
        self._renderer_backend = renderer
        self._renderer: Renderer | None = None
        c = self.client
        pb.setTimeStep(TIME_STEP, physicsClientId=c)
        pb.setGravity(*GRAVITY, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSolverIterations=100, physicsClientId=c)
        self._load_robot(urdf_path())
        #: per link of ``robot_assets.COM_LINKS`` the COM offset [m] the robot body has
        self.com_offsets: ComOffsets = com_offsets_key(None)
        self._own_model: OwnArmModel | None = None  # built at first use (own_model)
        self.robot_rebuilds = 0  # times the robot body was rebuilt for an episode's COMs
        self._finger_command = np.zeros(7)  # [rad/s] the last finger velocity command
        #: per marker (sorted ids) the print offset (dx_o, dz_o) [m] the object shows
        self.marker_offsets: tuple[tuple[float, float], ...] = tuple(
            (0.0, 0.0) for _ in obj.MARKER_CENTRES)
        self.object_rebuilds = 0  # times the object body was rebuilt for a print
        self._build_object()
        self.applied_torque = np.zeros(7)
        # nominal (mass [kg], principal inertia [kg m^2]) of the bodies that can be scaled
        self.nominal_inertials: dict[str, tuple[float, tuple[float, ...]]] = {}
        for name in INERTIAL_LINKS:
            info = pb.getDynamicsInfo(self.robot, self.link_index[name], physicsClientId=c)
            self.nominal_inertials[name] = (float(info[0]), tuple(map(float, info[2])))
        self.inertial_scales: dict[str, tuple[float, float]] = {
            n: (1.0, 1.0) for n in INERTIAL_LINKS}
        self.object_scales = (1.0, 1.0)  # (mass, lateral friction) multipliers

    # ---------------------------------------------------------------- building
    def _load_robot(self, path: Path) -> None:
        """Load the robot from the URDF ``path`` and set up what the world keeps about
        it: body id, joint and link indices, damping, fingertip friction, torque mode,
        camera link, link names, the monitored self-collision pairs."""
        c = self.client
        self.robot = pb.loadURDF(str(path), useFixedBase=True,
                                 flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        joint_index: dict[str, int] = {}
        self.link_index: dict[str, int] = {}
        for j in range(pb.getNumJoints(self.robot, physicsClientId=c)):
            info = pb.getJointInfo(self.robot, j, physicsClientId=c)
            joint_index[info[1].decode()] = j
            self.link_index[info[12].decode()] = j
        self.arm_joints = [joint_index[n] for n in ARM_JOINTS]
        self.finger_joints = [(joint_index[n], k) for n, k in FINGER_JOINTS]
        # model coordinate q_h[k] is read from the first URDF joint that carries it
        self.finger_read = [next(j for j, kk in self.finger_joints if kk == k) for k in range(7)]
        for link in range(-1, pb.getNumJoints(self.robot, physicsClientId=c)):
            pb.changeDynamics(self.robot, link, linearDamping=0.0, angularDamping=0.0,
                              physicsClientId=c)
        for name in FINGERTIP_LINKS:
            pb.changeDynamics(self.robot, self.link_index[name], lateralFriction=obj.FRICTION,
                              physicsClientId=c)
        pb.setJointMotorControlArray(self.robot, self.arm_joints, pb.VELOCITY_CONTROL,
                                     forces=[0.0] * 7, physicsClientId=c)
        self.camera_link = self.link_index["camera"]
        self._link_names = {v: k for k, v in self.link_index.items()} | {-1: "iiwa_link_0"}
        self._self_collision_pairs = self._monitored_link_pairs()
        self._movable = [j for j in range(pb.getNumJoints(self.robot, physicsClientId=c))
                         if pb.getJointInfo(self.robot, j, physicsClientId=c)[2]
                         != pb.JOINT_FIXED]

    def set_com_offsets(self, offsets_m: Mapping[str, Sequence[float]] | None) -> None:
        """Give the robot's bodies their episode's centres of mass: per link of
        ``robot_assets.COM_LINKS`` an offset [m] in its inertial frame (link frame axes)
        from the nominal COM (None, missing or zero: nominal). Realism
        ``robot.inertia_mismatch``, issue 13.

        ``changeDynamics`` cannot move an inertial frame, so the robot body is removed
        and loaded again from a URDF with the moved COMs (``robot_assets``, one file per
        distinct set of offsets), with the joint positions and velocities, the inertial
        scales (``inertial_scales``) and the finger motor command it had. An arm torque
        given since the last step is not carried over: PyBullet adds up the torques
        commanded before a step and clears them after it, so the arm's torque is a
        per-step command (``SimCore.step`` gives one before every step). The same
        offsets as now touch nothing (an ideal world never rebuilds); a reset that
        rebuilds was measured at 35 ms against 2.5 ms (``SimCore.reset``)."""
        want = com_offsets_key(offsets_m)
        if want == self.com_offsets:
            return
        c = self.client
        states = pb.getJointStates(self.robot, self._movable, physicsClientId=c)
        joints = dict(zip(self._movable, ((s[0], s[1]) for s in states), strict=True))
        pb.removeBody(self.robot, physicsClientId=c)
        self._load_robot(com_urdf_path(dict(zip(COM_LINKS, want, strict=True))))
        for j, (pos, vel) in joints.items():  # the same tree: the same joint indices
            pb.resetJointState(self.robot, j, pos, vel, physicsClientId=c)
        scales, self.inertial_scales = self.inertial_scales, {
            n: (1.0, 1.0) for n in INERTIAL_LINKS}
        self.set_inertial_scales(scales)  # the new body starts nominal
        self.set_finger_velocity(self._finger_command)
        self.com_offsets = want
        self._own_model = None
        self.robot_rebuilds += 1

    def _build_object(self) -> None:
        c = self.client
        mesh, texture = write_assets()
        shapes = [pb.GEOM_BOX] * len(obj.BOX_PARTS)
        self._object_collision = pb.createCollisionShapeArray(
            shapes, halfExtents=[list(p.half_extents) for p in obj.BOX_PARTS],
            collisionFramePositions=[list(p.centre) for p in obj.BOX_PARTS],
            physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_MESH, fileName=str(mesh), physicsClientId=c)
        #: print offsets (the content key of the mesh, object_assets) -> visual shape index
        self._object_visuals: dict[tuple[tuple[float, float], ...], int] = {
            self.marker_offsets: vis}
        # PyBullet's base pose is the pose of the inertial frame (the COM), not of the
        # object frame o; keep the offset to convert in both directions.
        self._object_com = obj.centre_of_mass()
        self._texture = pb.loadTexture(str(texture), physicsClientId=c)
        self.object = self._create_object(vis)
        sup_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=SUPPORT_HALF_EXTENTS,
                                          physicsClientId=c)
        sup_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=SUPPORT_HALF_EXTENTS,
                                       rgbaColor=[0.35, 0.3, 0.25, 1], physicsClientId=c)
        self.support = pb.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=sup_col,
                                          baseVisualShapeIndex=sup_vis,
                                          basePosition=[0, 0, -2], physicsClientId=c)
        pb.changeDynamics(self.support, -1, lateralFriction=0.6, physicsClientId=c)

    def _create_object(self, visual: int) -> int:
        """The object body around ``visual``: the collision boxes of
        ``models.grasp_object.BOX_PARTS``, nominal mass, inertia and friction, the
        marker atlas; parked below the floor (``reset`` places it)."""
        c = self.client
        body = pb.createMultiBody(
            baseMass=obj.mass(), baseCollisionShapeIndex=self._object_collision,
            baseVisualShapeIndex=visual, basePosition=[0, 0, -1],
            baseInertialFramePosition=list(self._object_com), physicsClientId=c)
        pb.changeDynamics(body, -1, lateralFriction=obj.FRICTION,
                          localInertiaDiagonal=list(np.diag(obj.inertia_at_com())),
                          physicsClientId=c)
        pb.changeVisualShape(body, -1, textureUniqueId=self._texture,
                             rgbaColor=[1, 1, 1, 1], physicsClientId=c)
        return body

    def set_marker_offsets(self, marker_offsets: Sequence[Sequence[float]] | None) -> None:
        """Render the markers at their printed positions: per marker (sorted ids) the
        offset (dx_o, dz_o) [m] in its plane (``ObjectDraw.marker_offsets_m``; () or
        zeros: nominal). Realism ``object.marker_print``, issue 13.

        Only the object's visual changes (the mesh of ``object_assets``; the vision
        service keeps the nominal geometry): the body is removed and created again
        around the print's visual shape (created once per distinct print) with the
        same collision boxes, mass and friction scales (``object_scales``), pose and
        velocity. The same print as now touches nothing (an ideal world never
        rebuilds); measured +2 ms per reset, +4 ms for a print not seen before."""
        n = len(obj.MARKER_CENTRES)
        want = (tuple((0.0, 0.0) for _ in range(n)) if is_nominal_print(marker_offsets)
                else tuple((float(dx), float(dz)) for dx, dz in marker_offsets))
        if len(want) != n or not np.all(np.isfinite(want)):
            raise ValueError(f"marker_offsets needs ({n}, 2) finite values, got {want}")
        if want == self.marker_offsets:
            return
        c = self.client
        if want not in self._object_visuals:  # a new print: write its mesh once
            mesh, _ = write_print_assets(want)
            self._object_visuals[want] = pb.createVisualShape(
                pb.GEOM_MESH, fileName=str(mesh), physicsClientId=c)
        pos, quat = pb.getBasePositionAndOrientation(self.object, physicsClientId=c)
        lin, ang = pb.getBaseVelocity(self.object, physicsClientId=c)
        pb.removeBody(self.object, physicsClientId=c)
        self.object = self._create_object(self._object_visuals[want])
        # both the inertial frame's (COM) pose, as read above
        pb.resetBasePositionAndOrientation(self.object, pos, quat, physicsClientId=c)
        pb.resetBaseVelocity(self.object, lin, ang, physicsClientId=c)
        scales, self.object_scales = self.object_scales, (1.0, 1.0)
        self.set_object_scales(*scales)  # the new body starts nominal
        self.marker_offsets = want
        self.object_rebuilds += 1

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray, q_h: np.ndarray,
              transform_object_to_base: np.ndarray) -> None:
        """Place the arm at q [rad] (at rest), fingers at q_h, object and support."""
        c = self.client
        for j, qj in zip(self.arm_joints, q, strict=True):
            pb.resetJointState(self.robot, j, float(qj), 0.0, physicsClientId=c)
        for j, k in self.finger_joints:
            pb.resetJointState(self.robot, j, float(q_h[k]), 0.0, physicsClientId=c)
        self.set_finger_velocity(np.zeros(7))
        inertial = transform_object_to_base.copy()
        inertial[:3, 3] = transform_object_to_base[:3, :3] @ self._object_com + inertial[:3, 3]
        pos, quat = _matrix_to_pose(inertial)
        pb.resetBasePositionAndOrientation(self.object, pos, quat, physicsClientId=c)
        pb.resetBaseVelocity(self.object, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        support = transform_object_to_base.copy()
        support[:3, 3] = transform_object_to_base[:3, :3] @ np.array(
            [0.0, -SUPPORT_HALF_EXTENTS[1], 0.0]) + transform_object_to_base[:3, 3]
        spos, squat = _matrix_to_pose(support)
        pb.resetBasePositionAndOrientation(self.support, spos, squat, physicsClientId=c)
        pb.resetBaseVelocity(self.support, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self.applied_torque = np.zeros(7)

    def move_support(self, transform_support_to_base: np.ndarray,
                     linear_velocity: np.ndarray, angular_velocity: np.ndarray) -> None:
        """Carry the mass-0 support (a kinematic body) to H_0^support with the twist
        ([m/s] of its origin, [rad/s]; base frame) that brings it there: the object rides
        on it through the friction contacts (``services.sim.support_motion``). The pose
        first: resetting it zeroes the body's velocity (measured)."""
        c = self.client
        pos, quat = _matrix_to_pose(np.asarray(transform_support_to_base, dtype=float))
        pb.resetBasePositionAndOrientation(self.support, pos, quat, physicsClientId=c)
        pb.resetBaseVelocity(self.support, list(map(float, linear_velocity)),
                             list(map(float, angular_velocity)), physicsClientId=c)

    def support_transform(self) -> np.ndarray:
        """H_0^support of the support box (its centre)."""
        return _pose_to_matrix(*pb.getBasePositionAndOrientation(
            self.support, physicsClientId=self.client))

    def arm_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q [rad], qd [rad/s]) of the 7 arm joints."""
        states = pb.getJointStates(self.robot, self.arm_joints, physicsClientId=self.client)
        return (np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def finger_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q_h [rad], qd_h [rad/s]) in the model's 7 finger coordinates."""
        states = pb.getJointStates(self.robot, self.finger_read, physicsClientId=self.client)
        return (np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def link_pose(self, link: str) -> np.ndarray:
        """H_0^link of a URDF link frame."""
        s = pb.getLinkState(self.robot, self.link_index[link], computeForwardKinematics=True,
                            physicsClientId=self.client)
        return _pose_to_matrix(s[4], s[5])

    def transform_camera_to_base(self) -> np.ndarray:
        """H_0^c, OpenCV camera axes (the URDF camera link is frame c of Table A.1)."""
        return self.link_pose("camera")

    def transform_object_to_base(self) -> np.ndarray:
        """H_0^o of the object."""
        pos, quat = pb.getBasePositionAndOrientation(self.object, physicsClientId=self.client)
        H = _pose_to_matrix(pos, quat)
        H[:3, 3] -= H[:3, :3] @ self._object_com
        return H

    def object_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """(linear [m/s] of its COM, angular [rad/s]) velocity of the object, base frame."""
        lin, ang = pb.getBaseVelocity(self.object, physicsClientId=self.client)
        return np.array(lin), np.array(ang)

    def finger_contacts(self) -> list[Contact]:
        """Contacts between any hand link and the object."""
        out = []
        names = self._link_names
        for cp in pb.getContactPoints(self.robot, self.object, physicsClientId=self.client):
            out.append(Contact(link=names.get(cp[3], str(cp[3])), normal_force=float(cp[9]),
                               position=tuple(float(x) for x in cp[6])))
        return out

    def support_contact_links(self) -> tuple[str, ...]:
        """Robot links touching the support."""
        cps = pb.getContactPoints(self.robot, self.support, physicsClientId=self.client)
        return tuple(sorted({self._link_names.get(cp[3], str(cp[3])) for cp in cps}))

    def self_collisions(self) -> tuple[tuple[str, str], ...]:
        """Pairs of robot links in contact among the monitored pairs (neither neighbours
        nor both in the hand, whose fingers may touch each other when they close)."""
        c, out = self.client, []
        for a, b in self._self_collision_pairs:
            if pb.getClosestPoints(self.robot, self.robot, 0.0, a, b, physicsClientId=c):
                out.append((self._link_names[a], self._link_names[b]))
        return tuple(out)

    def _monitored_link_pairs(self) -> list[tuple[int, int]]:
        """Link pairs with collision shapes at least two joints apart in the tree, not both
        in the hand (the hand link and its fingers)."""
        c = self.client
        parent = {j: pb.getJointInfo(self.robot, j, physicsClientId=c)[16]
                  for j in range(pb.getNumJoints(self.robot, physicsClientId=c))}
        parent[-1] = None

        def chain(j: int) -> list[int]:
            out = [j]
            while parent[out[-1]] is not None:
                out.append(parent[out[-1]])
            return out

        def joints_apart(a: int, b: int) -> int:
            ca, cb = chain(a), chain(b)
            common = next(x for x in ca if x in cb)
            return ca.index(common) + cb.index(common)

        hand = self.link_index["hand"]
        in_hand = {j for j in parent if hand in chain(j)}
        links = [j for j in parent
                 if pb.getCollisionShapeData(self.robot, j, physicsClientId=c)]
        return [(a, b) for i, a in enumerate(links) for b in links[i + 1:]
                if joints_apart(a, b) >= 2 and not (a in in_hand and b in in_hand)]

    def object_on_support(self) -> bool:
        """True if the object touches the support."""
        return bool(pb.getContactPoints(self.object, self.support, physicsClientId=self.client))

    # ------------------------------------------------------- per-episode physics
    def set_inertial_scales(self, scales: dict[str, tuple[float, float]]) -> None:
        """(mass, inertia) multipliers per link of ``INERTIAL_LINKS`` (missing: 1, 1)."""
        unknown = set(scales) - set(INERTIAL_LINKS)
        if unknown:
            raise ValueError(f"no inertial scaling for {sorted(unknown)}; valid: "
                             f"{', '.join(INERTIAL_LINKS)}")
        for name in INERTIAL_LINKS:
            want = tuple(float(x) for x in scales.get(name, (1.0, 1.0)))
            if want == self.inertial_scales[name]:
                continue
            mass, inertia = self.nominal_inertials[name]
            pb.changeDynamics(self.robot, self.link_index[name], mass=mass * want[0],
                              localInertiaDiagonal=[i * want[1] for i in inertia],
                              physicsClientId=self.client)
            self.inertial_scales[name] = want  # type: ignore[assignment]
            self._own_model = None

    def set_object_scales(self, mass_scale: float, friction_scale: float) -> None:
        """The object's mass (and inertia, the same density scaled) and its lateral
        friction, as multipliers of the nominal ``models.grasp_object`` values."""
        want = (float(mass_scale), float(friction_scale))
        if want == self.object_scales:
            return
        pb.changeDynamics(self.object, -1, mass=obj.mass() * want[0],
                          localInertiaDiagonal=list(np.diag(obj.inertia_at_com()) * want[0]),
                          lateralFriction=obj.FRICTION * want[1],
                          physicsClientId=self.client)
        self.object_scales = want

    def own_model(self) -> OwnArmModel:
        """The rigid-body model of the body PyBullet simulates now (nominal robot with
        the episode's COM offsets and inertial scales), built when those change
        (``services.sim.own_model``: PyBullet's own inverse dynamics can be stale)."""
        if self._own_model is None:
            self._own_model = OwnArmModel(
                episode_description(self.com_offsets, self.inertial_scales))
        return self._own_model

    def arm_dynamics(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(D(q) [kg m^2] 7x7, C(q, qd) qd + g(q) [N m]) of the arm in the sim's own
        model (fingers at their current angles, at rest)."""
        q_h, _ = self.finger_state()
        return self.own_model().dynamics(np.asarray(q, dtype=float),
                                         np.asarray(qd, dtype=float), q_h)

    # ---------------------------------------------------------------- actuation
    def set_arm_torque(self, tau: np.ndarray) -> None:
        """Joint torques [N m] for the next step (torque mode)."""
        self.applied_torque = np.asarray(tau, dtype=float).copy()
        pb.setJointMotorControlArray(self.robot, self.arm_joints, pb.TORQUE_CONTROL,
                                     forces=list(map(float, tau)), physicsClientId=self.client)

    def set_finger_velocity(self, qd_h: np.ndarray) -> None:
        """Drive active finger joints at qd_h [rad/s] (bounded torque), hold parked ones."""
        c = self.client
        self._finger_command = np.array(qd_h, dtype=float)
        for j, k in self.finger_joints:
            if k in ACTIVE_JOINTS:
                pb.setJointMotorControl2(self.robot, j, pb.VELOCITY_CONTROL,
                                         targetVelocity=float(qd_h[k]),
                                         force=float(MAX_TORQUE[k]), physicsClientId=c)
            else:
                pb.setJointMotorControl2(self.robot, j, pb.POSITION_CONTROL,
                                         targetPosition=float(PARKED_POSITIONS[k]),
                                         force=float(MAX_TORQUE[k]) * 5, physicsClientId=c)

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        """g(q) of the sim's own model [N m] (fingers at their current angles)."""
        q_h, _ = self.finger_state()
        return self.own_model().gravity(np.asarray(q, dtype=float), q_h)

    def step(self) -> None:
        """One physics step of TIME_STEP."""
        pb.stepSimulation(physicsClientId=self.client)

    # ---------------------------------------------------------------- camera
    @property
    def renderer_backend(self) -> Backend:
        """The camera's rendering backend ("egl" or "tiny")."""
        return self._renderer_backend

    def render(self, intrinsics: CameraIntrinsics) -> np.ndarray:
        """BGR image (H, W, 3) uint8 from the eye-in-hand camera, OpenCV convention.

        The renderer (EGL by default, see ``services.sim.camera``) is created at the
        first call, after the scene is complete.
        """
        if self._renderer is None:
            self._renderer = Renderer(self.client, self._renderer_backend)
        return self._renderer.render_bgr(self.transform_camera_to_base(), intrinsics)

    def close(self) -> None:
        """Disconnect the PyBullet client."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self.client is not None:
            pb.disconnect(physicsClientId=self.client)
            self.client = None
