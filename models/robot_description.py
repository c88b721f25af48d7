"""The arm + SDH2 hand + camera as a kinematic tree, as plain data (Table A.1).

One description feeds both the URDF generator (``models.urdf``, read by PyBullet and
pinocchio) and the symbolic CasADi model (``models.robot_casadi``), so that the two
dynamics models are built from the same numbers but by independent code paths.

Frames follow Table A.1: arm link i carries the thesis frame i (joint i rotates about
its z axis); ``flange`` is frame e, ``camera`` is frame c (OpenCV convention: z along
the optical axis, x right, y down in the image), ``hand`` is frame h of the SDH2.

Finger joints (Sec. 2.3): the model's 7 finger coordinates q_h1..q_h7 map onto 8 URDF
joints, because q_h1 turns fingers 1 and 3 in opposite senses: ``sdh2_knuckle_1`` and
``sdh2_knuckle_3`` both take q_h1. At q_h1 = 90 deg both knuckle frames are parallel
to frame h, and fingers 1 and 3 move in the y-z plane of frame h.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.errors import ModelError
from models.hand import fingertip_geometry
from models.params import ARM, ARM_BODIES, CAMERA_BODY, HAND, HAND_BODY, LIMITS, RigidBody

ARM_JOINTS: tuple[str, ...] = tuple(f"iiwa_joint_{i}" for i in range(1, 8))
ARM_LINKS: tuple[str, ...] = tuple(f"iiwa_link_{i}" for i in range(0, 8))

# URDF finger joints and the index of the model coordinate q_h (0-based) each one takes.
FINGER_JOINTS: tuple[tuple[str, int], ...] = (
    ("sdh2_knuckle_1", 0),
    ("sdh2_finger_1_proximal", 1),
    ("sdh2_finger_1_distal", 2),
    ("sdh2_finger_2_proximal", 3),
    ("sdh2_finger_2_distal", 4),
    ("sdh2_knuckle_3", 0),
    ("sdh2_finger_3_proximal", 5),
    ("sdh2_finger_3_distal", 6),
)

# CHOSEN: finger link masses [kg]. The thesis treats the hand as one body of 2.49 kg;
# we give each finger link a small mass for stable contacts in PyBullet and take it off
# the hand base, so that the total stays 2.49 kg.
FINGER_PROXIMAL_MASS = 0.06
FINGER_DISTAL_MASS = 0.04
# CHOSEN: finger cross-section [m]: width along the joint axis and thickness of the
# proximal link (SDH2 fingers are about 30 mm wide).
FINGER_WIDTH = 0.024
FINGER_THICKNESS = 0.02
# Finger 2 sits opposite fingers 1 and 3 on the same circle about z_h: the SDH2 finger
# bases form an equilateral triangle (l1 = r cos 60 deg, b1 = r sin 60 deg).
FINGER_BASE_RADIUS = float(np.hypot(HAND.l1, HAND.b1))
#: the distal links of the two grasping fingers 1 and 3 (their contacts hold the object)
FINGERTIP_LINKS = ("sdh2_finger_1_distal_link", "sdh2_finger_3_distal_link")


@dataclass(frozen=True)
class Box:
    """Box of full side lengths ``size`` [m] centred at ``xyz`` in the link frame."""

    size: tuple[float, float, float]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Cylinder:
    """Cylinder along its local z, centred at ``xyz`` [m], oriented by ``rpy`` [rad]."""

    radius: float
    length: float
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ConvexMesh:
    """Convex mesh given by its vertices [m] in the link frame (written as OBJ)."""

    name: str
    vertices: tuple[tuple[float, float, float], ...]


Shape = Box | Cylinder | ConvexMesh


@dataclass(frozen=True)
class Link:
    """A rigid body: inertial data in the link frame and its geometry."""

    name: str
    body: RigidBody | None
    shapes: tuple[Shape, ...] = ()
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)


@dataclass(frozen=True)
class Joint:
    """A joint: origin of the child frame in the parent frame, then rotation about axis."""

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    kind: str = "revolute"  # "revolute" | "fixed"
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    lower: float = 0.0  # [rad]
    upper: float = 0.0  # [rad]
    effort: float = 0.0  # [N m]
    velocity: float = 0.0  # [rad/s]


@dataclass(frozen=True)
class RobotDescription:
    """The whole tree: links and joints in parent-before-child order."""

    links: tuple[Link, ...]
    joints: tuple[Joint, ...]
    meta: dict[str, str] = field(default_factory=dict)

    def link(self, name: str) -> Link:
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(f"no link {name!r}; links: {[lk.name for lk in self.links]}")

    def joint(self, name: str) -> Joint:
        for joint in self.joints:
            if joint.name == name:
                return joint
        raise KeyError(f"no joint {name!r}; joints: {[j.name for j in self.joints]}")


def _segment_cylinder(d: tuple[float, float, float], radius: float) -> Cylinder:
    """Cylinder from the link origin to point ``d`` [m] (a stand-in for the link shell)."""
    v = np.asarray(d, dtype=float)
    length = float(np.linalg.norm(v))
    u = v / length
    # rpy that turns z onto u: R = Rz(yaw) Ry(pitch)
    pitch = float(np.arccos(np.clip(u[2], -1.0, 1.0)))
    yaw = float(np.arctan2(u[1], u[0]))
    mid = tuple(float(x) for x in v / 2)
    return Cylinder(radius=radius, length=length, xyz=mid, rpy=(0.0, pitch, yaw))


def fingertip_outline_yz(n_arc: int = 9) -> list[tuple[float, float]]:
    """Outline (y, z) [m] of the distal link of finger 1 in its joint frame (Fig. 2.3).

    The grasp surface is the arc of ``models.hand.fingertip_geometry`` (radius r_T2
    about C1, from height h_T1 up to its top end T1 (2.39)); the back of the finger is
    a flat face at y = -b_M. +y points at the opposing finger when the finger is
    straight.
    """
    arc = fingertip_geometry().arc_points(n_arc)[:, 1:]
    top_z = float(arc[-1, 1])
    back = [(-HAND.b_M, top_z), (-HAND.b_M, 0.0), (FINGER_THICKNESS / 2, 0.0)]
    return [(float(y), float(z)) for y, z in arc] + back


def _fingertip_mesh(name: str, mirror_y: bool) -> ConvexMesh:
    sign = -1.0 if mirror_y else 1.0
    half_w = FINGER_WIDTH / 2
    verts = tuple(
        (x, sign * y, z) for y, z in fingertip_outline_yz() for x in (-half_w, half_w)
    )
    return ConvexMesh(name=name, vertices=verts)


def _finger_links(idx: int, mirror_y: bool) -> list[Link]:
    prox_box = Box(size=(FINGER_WIDTH, FINGER_THICKNESS, HAND.h2), xyz=(0.0, 0.0, HAND.h2 / 2))
    prox_inertia = _box_inertia(FINGER_PROXIMAL_MASS, prox_box.size)
    dist_com_z = HAND.h_T4 / 2
    dist_inertia = _box_inertia(FINGER_DISTAL_MASS, (FINGER_WIDTH, HAND.b_M, HAND.h_T4))
    proximal = Link(
        name=f"sdh2_finger_{idx}_proximal_link",
        body=RigidBody(FINGER_PROXIMAL_MASS, (0.0, 0.0, HAND.h2 / 2), prox_inertia),
        shapes=(prox_box,),
        rgba=(0.25, 0.25, 0.25, 1.0),
    )
    distal = Link(
        name=f"sdh2_finger_{idx}_distal_link",
        body=RigidBody(FINGER_DISTAL_MASS, (0.0, 0.0, dist_com_z), dist_inertia),
        shapes=(_fingertip_mesh(f"sdh2_fingertip_{idx}", mirror_y),),
        rgba=(0.15, 0.15, 0.15, 1.0),
    )
    return [proximal, distal]


def _box_inertia(mass: float, size: tuple[float, float, float]) -> tuple[float, float, float]:
    a, b, c = size
    return (mass * (b * b + c * c) / 12, mass * (a * a + c * c) / 12, mass * (a * a + b * b) / 12)


def build_description() -> RobotDescription:
    """The iiwa 14 + camera + SDH2 tree of Table A.1 with the parameters of Tables A.2, A.3."""
    links: list[Link] = [Link(name="iiwa_link_0", body=None, shapes=(
        Cylinder(radius=0.09, length=ARM.l0, xyz=(0.0, 0.0, ARM.l0 / 2)),))]
    joints: list[Joint] = []
    offsets = ARM.joint_offsets()
    tau_limits = [v / 0.4 for v in LIMITS.tau_max]  # hardware limits, Table A.8 / 0.4
    qd_limits = [v / 0.4 for v in LIMITS.qd_max]
    radii = (0.07, 0.07, 0.065, 0.065, 0.06, 0.055, 0.045)
    for i in range(7):
        d, alpha = offsets[i]
        nxt = offsets[i + 1][0] if i < 6 else (0.0, 0.0, ARM.l7)
        joints.append(Joint(
            name=ARM_JOINTS[i], parent=ARM_LINKS[i], child=ARM_LINKS[i + 1],
            xyz=d, rpy=(alpha, 0.0, 0.0), axis=(0.0, 0.0, 1.0),
            lower=-LIMITS.q_max[i], upper=LIMITS.q_max[i],
            effort=tau_limits[i], velocity=qd_limits[i],
        ))
        links.append(Link(
            name=ARM_LINKS[i + 1], body=ARM_BODIES[i],
            shapes=(_segment_cylinder(nxt, radii[i]),),
            rgba=(1.0, 0.45, 0.05, 1.0) if i % 2 else (0.9, 0.9, 0.9, 1.0),
        ))

    # Table A.1 rows 7->e, 7->c, 7->h.
    links.append(Link(name="flange", body=None))
    joints.append(Joint("flange_joint", "iiwa_link_7", "flange", (0.0, 0.0, ARM.l7),
                        (0.0, 0.0, 0.0), kind="fixed"))
    links.append(Link(name="camera", body=CAMERA_BODY, shapes=(
        Box(size=(0.045, 0.045, 0.06), xyz=(0.0, 0.0, -0.03)),), rgba=(0.1, 0.1, 0.4, 1.0)))
    joints.append(Joint("camera_joint", "iiwa_link_7", "camera",
                        (0.0, ARM.d_c, ARM.l7 + ARM.l_c), (ARM.theta_c, 0.0, np.pi),
                        kind="fixed"))
    finger_mass = 3 * (FINGER_PROXIMAL_MASS + FINGER_DISTAL_MASS)
    hand_base = RigidBody(HAND_BODY.mass - finger_mass, HAND_BODY.com, HAND_BODY.inertia)
    links.append(Link(name="hand", body=hand_base, shapes=(
        Cylinder(radius=0.045, length=ARM.l_h - 0.004, xyz=(0.0, 0.0, -ARM.l_h / 2 - 0.002)),
        Box(size=(0.09, 0.09, 0.01), xyz=(0.0, 0.0, -0.005)),
    ), rgba=(0.3, 0.3, 0.3, 1.0)))
    joints.append(Joint("hand_joint", "iiwa_link_7", "hand",
                        (0.0, 0.0, ARM.l7 + ARM.l_h), (0.0, 0.0, np.pi / 2), kind="fixed"))

    # SDH2 fingers (Sec. 2.3, Table A.3).
    lim = dict(effort=2.0, velocity=LIMITS.qd_h_max[1])
    q_min, q_max = LIMITS.q_h_min, LIMITS.q_h_max
    for idx, y_sign, knuckle_yaw, knuckle_axis, prox_axis in (
        (1, -1.0, -np.pi / 2, (0.0, 0.0, 1.0), (-1.0, 0.0, 0.0)),
        (3, 1.0, np.pi / 2, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0)),
    ):
        knuckle = f"sdh2_knuckle_{idx}_link"
        links.append(Link(name=knuckle, body=RigidBody(1e-3, (0.0, 0.0, 0.0), (1e-7,) * 3)))
        joints.append(Joint(
            f"sdh2_knuckle_{idx}", "hand", knuckle, (HAND.l1, y_sign * HAND.b1, HAND.h1),
            (0.0, 0.0, knuckle_yaw), axis=knuckle_axis, lower=q_min[0], upper=q_max[0],
            effort=2.0, velocity=LIMITS.qd_h_max[0]))
        prox, dist = _finger_links(idx, mirror_y=(idx == 3))
        links += [prox, dist]
        k_prox = 1 if idx == 1 else 5
        joints.append(Joint(f"sdh2_finger_{idx}_proximal", knuckle, prox.name, (0.0, 0.0, 0.0),
                            (0.0, 0.0, 0.0), axis=prox_axis, lower=q_min[k_prox],
                            upper=q_max[k_prox], **lim))
        joints.append(Joint(f"sdh2_finger_{idx}_distal", prox.name, dist.name,
                            (0.0, 0.0, HAND.h2), (0.0, 0.0, 0.0), axis=prox_axis,
                            lower=q_min[k_prox + 1], upper=q_max[k_prox + 1], **lim))
    # CHOSEN: finger 2 moves in the x-z plane of frame h; its frame is turned by pi/2
    # about z_h (local y = -x_h) and positive angles swing it toward -x_h, so that its
    # parked pose (90, 60) deg points it away from the grasp region between fingers 1, 3.
    prox2, dist2 = _finger_links(2, mirror_y=False)
    links += [prox2, dist2]
    joints.append(Joint("sdh2_finger_2_proximal", "hand", prox2.name,
                        (-FINGER_BASE_RADIUS, 0.0, HAND.h1), (0.0, 0.0, np.pi / 2),
                        axis=(-1.0, 0.0, 0.0), lower=q_min[3], upper=q_max[3], **lim))
    joints.append(Joint("sdh2_finger_2_distal", prox2.name, dist2.name, (0.0, 0.0, HAND.h2),
                        (0.0, 0.0, 0.0), axis=(-1.0, 0.0, 0.0), lower=q_min[4],
                        upper=q_max[4], **lim))
    return RobotDescription(links=tuple(links), joints=tuple(joints),
                            meta={"name": "iiwa14_sdh2_camera"})


def finger_joint_values(q_h: np.ndarray | list[float]) -> dict[str, float]:
    """URDF finger joint values [rad] for the model's 7 finger coordinates q_h (Sec. 2.3)."""
    q_h = np.asarray(q_h, dtype=float)
    if q_h.shape != (7,):
        raise ModelError(f"q_h must have 7 entries, got shape {q_h.shape}")
    return {name: float(q_h[k]) for name, k in FINGER_JOINTS}
