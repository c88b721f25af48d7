"""Every parameter of the thesis, in one typed place (Tables A.1-A.8), SI units.

Each block names the table it comes from. Values the thesis does not give are marked
``CHOSEN`` with where the number comes from and why; the closing note of the foundation
issue lists them all.

Angles are stored in radians; the tables print degrees, so each such value is written
as ``np.deg2rad(<table value>)`` to keep the table readable.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _deg(values: list[float] | tuple[float, ...]) -> tuple[float, ...]:
    return tuple(float(v) for v in np.deg2rad(np.asarray(values, dtype=float)))


# --------------------------------------------------------------------------------------
# Table A.1 / A.2: KUKA LBR iiwa 14 R820 geometry and inertia
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmGeometry:
    """Lengths of Table A.2 used by the frame chain of Table A.1 [m]."""

    l0: float = 0.1525
    l1: float = 0.2075
    l2: float = 0.2325
    l3: float = 0.1875
    l4: float = 0.2125
    l5: float = 0.1875
    l6: float = 0.0796
    l7: float = 0.0724
    l_c: float = 0.06904  # flange-to-camera offset along z7 (Table A.1 row 7->c)
    l_h: float = 0.1043  # flange-to-hand offset along z7 (Table A.1 row 7->h)
    d1: float = 0.013
    d3: float = 0.011
    d5: float = 0.062
    d_c: float = 0.135  # camera offset along y7 (Table A.1 row 7->c)
    # CHOSEN: camera tilt theta_c about x (Table A.1 row 7->c, R = Rz(pi) Rx(theta_c)).
    # The thesis gives no number. With -27 deg the optical axis at start pose (6.1a)
    # meets the plane z = 0.2 m at x = 0.688 m, y = 0, i.e. 13 mm from the middle of
    # the Monte-Carlo object region x in [0.6, 0.75] (Sec. 6.3); from (6.1b) it meets
    # it at (0.67, 0.23) m. The half field of view (atan(512 / fx) = 24.5 deg) then
    # covers the region with margin. Checked by tests/test_robot.py.
    theta_c: float = float(np.deg2rad(-27.0))

    def joint_offsets(self) -> tuple[tuple[tuple[float, float, float], float], ...]:
        """Table A.1 rows 0->1 .. 6->7: (d_i^j in frame i [m], fixed Rx angle [rad])."""
        return (
            ((0.0, 0.0, self.l0), 0.0),
            ((0.0, -self.d1, self.l1), -np.pi / 2),
            ((0.0, -self.l2, self.d1), np.pi / 2),
            ((0.0, self.d3, self.l3), np.pi / 2),
            ((0.0, self.l4, self.d3), -np.pi / 2),
            ((0.0, -self.d5, self.l5), -np.pi / 2),
            ((0.0, -self.l6, self.d5), np.pi / 2),
        )


@dataclass(frozen=True)
class RigidBody:
    """Mass [kg], COM offset in its parent frame [m], principal inertia at the COM [kg m^2].

    The principal axes are parallel to the parent frame (Table A.1: R_i^bi = E).
    """

    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float]


# Masses and inertias: Table A.2.
# CHOSEN: COM offsets s_li (Table A.1 rows i->bi) are not given in the thesis. They are
# taken from the independent iiwa 14 model shipped with PyBullet
# (pybullet_data/kuka_iiwa/model.urdf, R. Krug and T. Stoyanov, Orebro University),
# whose link COMs were re-expressed in the thesis frames i (the two models' link frames
# differ by a constant shift along z_i and, for links 2, 5, 6, a rotation of pi about
# z_i). tests/test_robot.py re-derives these numbers from that file.
ARM_BODIES: tuple[RigidBody, ...] = (
    RigidBody(6.495, (0.0, -0.03, 0.125), (0.069076, 0.071108, 0.020062)),
    RigidBody(8.807, (-0.0003, -0.059, 0.055), (0.082470, 0.016411, 0.087351)),
    # CORRECTED: Table A.2 prints I_b3,zz = 0.055448, which breaks the triangle
    # inequality I_zz <= I_xx + I_yy = 0.045881 that every real body obeys (PyBullet
    # rejects it and zeroes the inertia). We use 0.045, just inside the bound.
    RigidBody(2.8, (0.0, 0.03, 0.102), (0.023015, 0.022866, 0.045)),
    RigidBody(5.283, (0.0, 0.067, 0.045), (0.047278, 0.009647, 0.046652)),
    RigidBody(1.889, (-0.0001, -0.021, 0.048), (0.013835, 0.011685, 0.005718)),
    RigidBody(2.32, (0.0, -0.0006, 0.0624), (0.007327, 0.004776, 0.006067)),
    RigidBody(0.863, (0.0, 0.0, 0.0214), (0.000884, 0.000888, 0.001105)),
)

# CHOSEN: camera COM s_c (Table A.1 row c->bc): the Basler avA1000 housing with lens is
# about 60 mm deep behind the optical centre; we put its COM 30 mm behind the camera
# frame origin along the optical axis.
CAMERA_BODY = RigidBody(0.63, (0.0, 0.0, -0.03), (0.001662, 0.000823, 0.001317))
# CHOSEN: hand COM s_h (Table A.1 row h->bh): the SDH2 base is a cylinder between the
# flange adapter and the finger bases (frame h); we put the COM on its axis 45 mm below
# frame h, i.e. inside the base housing (the fingers carry little mass).
HAND_BODY = RigidBody(2.49, (0.0, 0.0, -0.045), (0.008200, 0.008254, 0.003503))


# --------------------------------------------------------------------------------------
# Table A.3: Schunk SDH2 hand
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HandParams:
    """SDH2 geometry of Table A.3 [m, rad] (Fig. 2.3 is missing from the text copy)."""

    h1: float = 0.0415
    b1: float = 0.033
    l1: float = 0.01905
    h2: float = 0.0865
    b_M: float = 0.01529
    b_T1: float = 0.01482
    b_T2: float = 0.00515
    h_T1: float = 0.01851
    h_T2: float = 0.03326
    h_T3: float = 0.0475
    h_T4: float = 0.06606
    r_T1: float = 0.060
    r_T2: float = 0.061
    s_T: float = 0.06626
    s_C: float = 0.05675
    theta: float = float(np.deg2rad(54.42))
    eta: float = float(np.deg2rad(4.46))
    q_h0: tuple[float, ...] = _deg([90, -10, 0, 90, 60, -10, 0])


# --------------------------------------------------------------------------------------
# Table A.4: camera intrinsics (Basler avA1000-100gc), 1024 x 1024 px
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics [px] of Table A.4 (3.1)-(3.5). Distortion: not given, zero."""

    fx: float = 1122.98
    fy: float = 1122.28
    cx: float = 513.52
    cy: float = 507.50
    width: int = 1024
    height: int = 1024

    def scaled(self, scale: float) -> CameraIntrinsics:
        """Intrinsics of the same camera at ``scale`` times the resolution.

        Pixel centres are kept consistent: a point at pixel u in the full image lands at
        (u + 0.5) * scale - 0.5 in the scaled one.
        """
        return CameraIntrinsics(
            fx=self.fx * scale,
            fy=self.fy * scale,
            cx=(self.cx + 0.5) * scale - 0.5,
            cy=(self.cy + 0.5) * scale - 0.5,
            width=int(round(self.width * scale)),
            height=int(round(self.height * scale)),
        )

    def matrix(self) -> np.ndarray:
        """K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (3.4)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------
# Table A.5: Kalman filter covariances
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KalmanParams:
    """Covariances of Table A.5.

    R_k is printed with 6 entries for the 7-dim output [quaternion (4), distance (3)];
    the thesis derived it from the pose noise, which is 6-dimensional. We keep the
    printed value 0.0004 for all 7 output entries (the quaternion's 4 components each
    get 0.0004); the estimator issue may refine this.
    """

    r_diag: tuple[float, ...] = (0.0004,) * 7
    q_diag: tuple[float, ...] = (2.5, 2.5, 2.5, 10.0, 10.0, 10.0)


# --------------------------------------------------------------------------------------
# Tables A.6, A.7: controller gains
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmControlParams:
    """Computed torque + integral action (5.1)-(5.3) and torque loop (2.18), Table A.6."""

    k0: tuple[float, ...] = (1200.0,) * 7
    k1: tuple[float, ...] = (60.0,) * 7
    k_i: tuple[float, ...] = (8000.0,) * 7
    k_tau: tuple[float, ...] = (4.0, 4.0, 4.0, 5.0, 3.0, 2.5, 2.5)
    d_tau: tuple[float, ...] = (0.015, 0.015, 0.015, 0.02, 0.01, 0.01, 0.01)
    rotor_inertia_b: tuple[float, ...] = (10.83, 10.83, 4.89, 4.89, 1.47, 0.47, 0.47)


@dataclass(frozen=True)
class HandControlParams:
    """Finger PI on top of the SDH2 velocity controller (5.4)-(5.5), Table A.7.

    Table A.7 prints 6 entries for 7 finger joints; the same gain applies to all.
    """

    k_p: float = 2.0
    k_i: float = 0.5
    period: float = 0.02  # [s] the SDH2 accepts set-points at most every 20 ms


# --------------------------------------------------------------------------------------
# Table A.8: limits
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Limits:
    """Bounds of Table A.8, SI units."""

    q_max: tuple[float, ...] = _deg([170, 120, 170, 120, 170, 120, 175])  # [rad]
    qd_max: tuple[float, ...] = _deg([0.4 * v for v in (85, 85, 100, 75, 130, 135, 135)])
    tau_max: tuple[float, ...] = tuple(0.4 * v for v in (320, 320, 176, 176, 110, 40, 40))
    coriolis_max: tuple[float, ...] = (8.5, 10.0, 5.0, 5.7, 1.5, 1.8, 0.25)  # [N m] (4.32)
    q_h_min: tuple[float, ...] = _deg([0, -90, -90, -90, -90, -90, -90])
    q_h_max: tuple[float, ...] = _deg([90, 90, 90, 90, 90, 90, 90])
    qd_h_max: tuple[float, ...] = _deg([80, 100, 100, 100, 100, 100, 100])  # [rad/s]
    qdd_h_max: tuple[float, ...] = _deg(
        [1000 * v for v in (5, 0.4, 1.5, 0.4, 1.5, 0.4, 1.5)]
    )  # [rad/s^2]
    # grasp state q_G = [d_G, phi_G, y_G, z_G] (2.26)-(2.29)
    q_g_min: tuple[float, ...] = (0.0, float(np.deg2rad(-10)), -0.030, 0.160)
    q_g_max: tuple[float, ...] = (0.080, float(np.deg2rad(10)), 0.030, 0.170)
    t1_range: tuple[float, float] = (4.0, 7.0)  # [s]
    t3_range: tuple[float, float] = (4.0, 7.0)  # [s]
    image_min: tuple[float, float] = (0.0, 0.0)  # [px] (4.36)
    image_max: tuple[float, float] = (1024.0, 1024.0)  # [px]
    image_step_max: tuple[float, float] = (50.0, 50.0)  # [px] per node (4.37)
    grasp_point_tol: tuple[float, ...] = (0.0005, 0.0005, 0.0005)  # [m] (4.23)
    hand_origin_tol: tuple[float, ...] = (0.0005, 0.0005, 0.0005)  # [m] (4.26)

    @property
    def tau_rated(self) -> tuple[float, ...]:
        """[N m] the hardware's rated joint torques: Table A.8 holds 0.4 x these, so
        tau_rated = tau_max / 0.4 (the sim's and controller's saturation)."""
        return tuple(v / 0.4 for v in self.tau_max)


# --------------------------------------------------------------------------------------
# Chapter 6: start and goal states
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """Start states (6.1a), (6.1b), goal (6.2), object region (6.3), T2 [rad, m, s]."""

    q0_a: tuple[float, ...] = _deg([0, 0, 0, -40, 0, 100, 90])
    q0_b: tuple[float, ...] = _deg([55, 39.5, -6.6, -22, -36.3, 110.6, 134])
    t2: float = 0.5  # [s] duration of the grasp swing (segment 2)
    object_xyz_min: tuple[float, float, float] = (0.6, -0.2, 0.15)
    object_xyz_max: tuple[float, float, float] = (0.75, 0.2, 0.25)
    object_alpha_gamma_max: float = float(np.deg2rad(2.5))
    object_beta_max: float = float(np.deg2rad(15.0))

    @property
    def q_goal(self) -> tuple[float, ...]:
        """Goal (6.2): q_T = (6.1a)."""
        return self.q0_a


GRAVITY = (0.0, 0.0, -9.81)  # [m/s^2] along -z of frame 0
#: [s] the physics and control step: the controller runs at 1 kHz (Sec. 5), the sim steps
#: once per command, and the step index k of a message is round(stamp / TIME_STEP)
TIME_STEP = 1e-3

ARM = ArmGeometry()
HAND = HandParams()
CAMERA = CameraIntrinsics()
KALMAN = KalmanParams()
ARM_CONTROL = ArmControlParams()
HAND_CONTROL = HandControlParams()
LIMITS = Limits()
#: [N m] rated joint torques (Table A.8 / 0.4), the actuators' saturation
TAU_RATED = np.asarray(LIMITS.tau_rated)
#: [deg] the largest |q6| a plan may bend the wrist to (not in the thesis): links 5 and 7
#: of the collision model touch at |q6| = 111.86 deg whatever the other joints (an
#: in-process probe with PyBullet's closest points on the generated URDF: 2.2 mm apart
#: at 110 deg, 12.3 mm at 100 deg; tests/test_viewpoint.py checks 114 deg). CHOSEN
#: 108 deg, about 4 deg short of contact. Planned problems widen it to the |q6| of
#: their own fixed ends (a start already beyond it may come back).
WRIST_FOLD_MAX_DEG = 108.0
TAU_RATED.setflags(write=False)
SCENARIO = Scenario()


@dataclass(frozen=True)
class AllParams:
    """Bundle of every table, for services that take one parameter object."""

    arm: ArmGeometry = field(default_factory=ArmGeometry)
    hand: HandParams = field(default_factory=HandParams)
    camera: CameraIntrinsics = field(default_factory=CameraIntrinsics)
    kalman: KalmanParams = field(default_factory=KalmanParams)
    arm_control: ArmControlParams = field(default_factory=ArmControlParams)
    hand_control: HandControlParams = field(default_factory=HandControlParams)
    limits: Limits = field(default_factory=Limits)
    scenario: Scenario = field(default_factory=Scenario)
