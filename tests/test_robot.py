"""Arm model: pinocchio vs an independent iiwa model, vs PyBullet, vs CasADi, vs finite
differences, and the structural properties of D(q) and C(q, qd) (Sec. 2.2)."""

from __future__ import annotations

import sys
import threading

import numpy as np
import pybullet as pb
import pybullet_data
import pytest
from scipy.spatial.transform import Rotation

from models.params import ARM, ARM_BODIES, HAND, LIMITS, SCENARIO
from models.robot import Robot, RobotError
from models.robot_casadi import CasadiRobot
from models.robot_description import FINGER_JOINTS

RNG_SEED = 20260101
Q_MAX = np.asarray(LIMITS.q_max)

# pybullet_data/kuka_iiwa/model.urdf link i frame, expressed in our (thesis) frame i:
# a shift along z_i [m] and a turn about z_i [rad] (measured once, see module docstring
# of models.params for the COM offsets derived from the same relation).
PB_LINK_IN_THESIS = (
    (0.005, 0.0), (0.013, np.pi), (-0.028, 0.0), (0.011, 0.0),
    (-0.028, np.pi), (0.062, np.pi), (0.0014, 0.0),
)


def _random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-Q_MAX, Q_MAX, size=(n, 7))


def _pose(pos, quat_xyzw) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    T[:3, 3] = pos
    return T


def _z_shift_turn(dz: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[2, 3] = dz
    return T


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.fixture(scope="module")
def casadi_robot() -> CasadiRobot:
    return CasadiRobot()


@pytest.fixture(scope="module")
def bullet():
    cid = pb.connect(pb.DIRECT)
    yield cid
    pb.disconnect(cid)


def test_fk_equals_pybullet_iiwa_model(robot: Robot, bullet: int) -> None:
    """Every link frame and the flange match the independent iiwa 14 URDF to 0.1 mm."""
    body = pb.loadURDF(pybullet_data.getDataPath() + "/kuka_iiwa/model.urdf",
                       useFixedBase=True, physicsClientId=bullet)
    rels = [_z_shift_turn(*r) for r in PB_LINK_IN_THESIS]
    flange_in_pb7 = _z_shift_turn(ARM.l7 - 0.0014, 0.0)
    worst_pos, worst_rot = 0.0, 0.0
    for q in _random_q(np.random.default_rng(RNG_SEED), 120):
        for j in range(7):
            pb.resetJointState(body, j, q[j], physicsClientId=bullet)
        frames = robot.fk_all(q)
        for j in range(7):
            state = pb.getLinkState(body, j, computeForwardKinematics=True,
                                    physicsClientId=bullet)
            T_pb = _pose(state[4], state[5])
            T_ours = frames[f"link{j + 1}"] @ rels[j]
            worst_pos = max(worst_pos, np.linalg.norm(T_pb[:3, 3] - T_ours[:3, 3]))
            worst_rot = max(worst_rot, np.abs(T_pb[:3, :3] - T_ours[:3, :3]).max())
            if j == 6:
                T_fl = T_pb @ flange_in_pb7
                worst_pos = max(worst_pos, np.linalg.norm(T_fl[:3, 3] - frames["flange"][:3, 3]))
    assert worst_pos < 1e-4
    assert worst_rot < 1e-6


def test_com_offsets_rederived_from_pybullet_model(robot: Robot, bullet: int) -> None:
    """The chosen COM offsets s_li are the PyBullet model's COMs in the thesis frames."""
    body = pb.loadURDF(pybullet_data.getDataPath() + "/kuka_iiwa/model.urdf",
                       useFixedBase=True, physicsClientId=bullet)
    q = np.array([0.3, -0.4, 0.5, -1.0, 0.7, 0.2, -0.6])
    for j in range(7):
        pb.resetJointState(body, j, q[j], physicsClientId=bullet)
    frames = robot.fk_all(q)
    for j in range(7):
        com_world = np.array(pb.getLinkState(body, j, computeForwardKinematics=True,
                                             physicsClientId=bullet)[0])
        T = frames[f"link{j + 1}"]
        com_thesis = T[:3, :3].T @ (com_world - T[:3, 3])
        np.testing.assert_allclose(com_thesis, ARM_BODIES[j].com, atol=1e-4)


@pytest.fixture(scope="module")
def our_urdf_in_bullet(robot: Robot, bullet: int):
    body = pb.loadURDF(robot.urdf_path(), useFixedBase=True,
                       flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=bullet)
    pb.setGravity(0, 0, -9.81, physicsClientId=bullet)
    names = {}
    movable = []
    for j in range(pb.getNumJoints(body, physicsClientId=bullet)):
        info = pb.getJointInfo(body, j, physicsClientId=bullet)
        if info[2] != pb.JOINT_FIXED:
            movable.append(info[1].decode())
        names[info[1].decode()] = j
    return body, names, movable


def _bullet_dof_vector(q: np.ndarray, movable: list[str]) -> list[float]:
    finger = {name: HAND.q_h0[k] for name, k in FINGER_JOINTS}
    arm = {f"iiwa_joint_{i + 1}": q[i] for i in range(7)}
    return [float(arm.get(n, finger.get(n, 0.0))) for n in movable]


def test_mass_matrix_and_gravity_equal_pybullet(robot: Robot, bullet: int,
                                                our_urdf_in_bullet) -> None:
    """pinocchio D(q), g(q) equal PyBullet's on the generated URDF to 1e-6 relative."""
    body, _, movable = our_urdf_in_bullet
    arm_idx = [movable.index(f"iiwa_joint_{i + 1}") for i in range(7)]
    for q in _random_q(np.random.default_rng(RNG_SEED + 1), 30):
        x = _bullet_dof_vector(q, movable)
        M_pb = np.array(pb.calculateMassMatrix(body, x, physicsClientId=bullet))
        M_pb = M_pb[np.ix_(arm_idx, arm_idx)]
        g_pb = np.array(pb.calculateInverseDynamics(body, x, [0.0] * len(x), [0.0] * len(x),
                                                    physicsClientId=bullet))[arm_idx]
        D, g = robot.mass_matrix(q), robot.gravity(q)
        assert np.abs(D - M_pb).max() <= 1e-6 * np.abs(M_pb).max()
        assert np.abs(g - g_pb).max() <= 1e-6 * max(1.0, np.abs(g_pb).max())


def test_casadi_equals_pinocchio(robot: Robot, casadi_robot: CasadiRobot) -> None:
    """The CasADi model built from the description equals pinocchio to 1e-9."""
    for q in _random_q(np.random.default_rng(RNG_SEED + 2), 40):
        D = robot.mass_matrix(q)
        assert np.abs(np.array(casadi_robot.mass_matrix(q)) - D).max() <= 1e-9 * np.abs(D).max()
        g = robot.gravity(q)
        g_ca = np.array(casadi_robot.gravity(q)).ravel()
        assert np.abs(g_ca - g).max() <= 1e-9 * max(1.0, np.abs(g).max())
        for frame in ("flange", "hand", "camera", "link4"):
            np.testing.assert_allclose(np.array(casadi_robot.fk[frame](q)), robot.fk(q, frame),
                                       atol=1e-9)
            np.testing.assert_allclose(np.array(casadi_robot.jacobian[frame](q)),
                                       robot.jacobian(q, frame), atol=1e-9)


@pytest.mark.parametrize("frame", ["flange", "hand", "camera", "link3"])
def test_jacobian_equals_finite_differences(robot: Robot, frame: str) -> None:
    """[J_v; J_w] (2.6)-(2.8) equal central differences of the frame pose."""
    h = 1e-6
    for q in _random_q(np.random.default_rng(RNG_SEED + 3), 10):
        J = robot.jacobian(q, frame)
        J_fd = np.zeros((6, 7))
        for j in range(7):
            dq = np.zeros(7)
            dq[j] = h
            Tp, Tm = robot.fk(q + dq, frame), robot.fk(q - dq, frame)
            J_fd[:3, j] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            rot = Rotation.from_matrix(Tp[:3, :3] @ Tm[:3, :3].T).as_rotvec()
            J_fd[3:, j] = rot / (2 * h)
        np.testing.assert_allclose(J, J_fd, atol=1e-7)


def test_mass_matrix_symmetric_positive_definite(robot: Robot) -> None:
    for q in _random_q(np.random.default_rng(RNG_SEED + 4), 50):
        D = robot.mass_matrix(q)
        np.testing.assert_array_equal(D, D.T)
        assert np.linalg.eigvalsh(D).min() > 1e-3


def test_d_dot_minus_two_c_is_skew(robot: Robot) -> None:
    """dD/dt - 2 C(q, qd) is skew-symmetric (Christoffel C of (2.13)-(2.14))."""
    rng = np.random.default_rng(RNG_SEED + 5)
    h = 1e-6
    for q in _random_q(rng, 20):
        qd = rng.uniform(-1.0, 1.0, 7)
        D_dot = (robot.mass_matrix(q + h * qd) - robot.mass_matrix(q - h * qd)) / (2 * h)
        N = D_dot - 2 * robot.coriolis_matrix(q, qd)
        assert np.abs(N + N.T).max() < 1e-6
        np.testing.assert_allclose(robot.coriolis_matrix(q, qd) @ qd, robot.coriolis(q, qd),
                                   atol=1e-9)


def test_rnea_equals_lagrange_terms(robot: Robot) -> None:
    """RNEA = D qdd + C qd + g (2.9) and ABA inverts it."""
    rng = np.random.default_rng(RNG_SEED + 6)
    for q in _random_q(rng, 20):
        qd, qdd = rng.uniform(-1, 1, 7), rng.uniform(-3, 3, 7)
        tau = robot.inverse_dynamics(q, qd, qdd)
        expected = robot.mass_matrix(q) @ qdd + robot.coriolis(q, qd) + robot.gravity(q)
        np.testing.assert_allclose(tau, expected, atol=1e-9)
        np.testing.assert_allclose(robot.forward_dynamics(q, qd, tau), qdd, atol=1e-8)


def test_fixed_frames_follow_table_a1(robot: Robot) -> None:
    """Camera and hand frames sit where Table A.1 puts them relative to frame 7."""
    q = np.random.default_rng(RNG_SEED + 7).uniform(-1, 1, 7)
    T7 = robot.fk(q, "link7")
    T7c = np.linalg.inv(T7) @ robot.fk(q, "camera")
    np.testing.assert_allclose(T7c[:3, 3], [0, ARM.d_c, ARM.l7 + ARM.l_c], atol=1e-12)
    R_expected = Rotation.from_euler("ZX", [np.pi, ARM.theta_c]).as_matrix()
    np.testing.assert_allclose(T7c[:3, :3], R_expected, atol=1e-12)
    T7h = np.linalg.inv(T7) @ robot.fk(q, "hand")
    np.testing.assert_allclose(T7h[:3, 3], [0, 0, ARM.l7 + ARM.l_h], atol=1e-12)
    np.testing.assert_allclose(T7h[:3, :3], Rotation.from_euler("z", np.pi / 2).as_matrix(),
                               atol=1e-12)


def test_camera_tilt_points_at_object_region(robot: Robot) -> None:
    """theta_c: at (6.1a) the optical axis meets z = 0.2 m within 2 cm of the region middle."""
    lo, hi = np.array(SCENARIO.object_xyz_min), np.array(SCENARIO.object_xyz_max)
    centre = (lo + hi) / 2
    T = robot.fk(SCENARIO.q0_a, "camera")
    origin, axis = T[:3, 3], T[:3, 2]
    hit = origin + (centre[2] - origin[2]) / axis[2] * axis
    assert np.linalg.norm(hit[:2] - centre[:2]) < 0.02
    # every corner of the region is inside the field of view from (6.1a)
    for corner in np.array(np.meshgrid(*zip(lo, hi, strict=True))).T.reshape(-1, 3):
        p_cam = T[:3, :3].T @ (corner - origin)
        assert p_cam[2] > 0
        assert abs(p_cam[0] / p_cam[2]) < 512 / 1122.98
        assert abs(p_cam[1] / p_cam[2]) < 507 / 1122.28


def test_bad_input_raises_robot_error(robot: Robot) -> None:
    with pytest.raises(RobotError):
        robot.fk(np.zeros(6), "flange")
    with pytest.raises(RobotError):
        robot.mass_matrix([np.nan] * 7)
    with pytest.raises(RobotError, match="valid"):
        robot.fk(np.zeros(7), "elbow")


def test_every_inertia_is_physical() -> None:
    """Principal inertias obey the triangle inequality (Table A.2 as corrected)."""
    from models.robot_description import build_description

    for link in build_description().links:
        if link.body is None:
            continue
        a, b, c = link.body.inertia
        assert link.body.mass > 0
        assert a + b >= c and a + c >= b and b + c >= a, link.name


def test_one_robot_used_by_two_threads_gives_each_its_own_results(robot: Robot) -> None:
    """A node's worker and its callbacks (or a test's fake peer) share one Robot: a shared
    pin.Data let one thread read the other's forward kinematics (a flaky lockstep test)."""
    qs = [np.asarray(SCENARIO.q0_a) + 0.1 * k for k in range(2)]
    expected = [Robot().fk(q, "camera") for q in qs]
    wrong = [0, 0]
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible
    try:
        def work(k: int) -> None:
            for _ in range(3000):
                if not np.array_equal(robot.fk(qs[k], "camera"), expected[k]):
                    wrong[k] += 1

        threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    assert wrong == [0, 0]
