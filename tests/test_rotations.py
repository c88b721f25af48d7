"""Tests of models/rotations.py: (2.1)-(2.3), (3.7)-(3.14), Hamilton [w, x, y, z]."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models.rotations import (
    homogeneous,
    invert_homogeneous,
    matrix_from_quat,
    omega_matrix,
    omega_matrix_body,
    omega_matrix_world,
    quat_align_sign,
    quat_conjugate,
    quat_from_axis_angle,
    quat_from_matrix,
    quat_from_xyzw,
    quat_identity,
    quat_multiply,
    quat_normalize,
    quat_rate_body,
    quat_rate_world,
    quat_to_xyzw,
    rot_x,
    rot_y,
    rot_z,
    rotation_angle_between,
)

RNG_SEED = 1234


def random_quats(n: int, seed: int = RNG_SEED) -> np.ndarray:
    """n random unit quaternions [w, x, y, z] with both signs of w."""
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quat_exp(omega: np.ndarray, t: float) -> np.ndarray:
    """Quaternion of the rotation by angle |omega| t about omega (3.7)."""
    angle = np.linalg.norm(omega) * t
    return quat_from_axis_angle(omega, angle)


def skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


# ---------------------------------------------------------------- elementary rotations
@pytest.mark.parametrize(
    ("fn", "axis"), [(rot_x, "x"), (rot_y, "y"), (rot_z, "z")], ids=["x", "y", "z"]
)
def test_elementary_rotations_match_scipy_and_axis_angle(fn, axis):
    """(2.1a)-(2.1c) are the active rotations about x, y, z, and equal (3.7) -> (3.10b)."""
    e = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis]
    for angle in (-2.5, -0.3, 0.0, 0.7, np.pi):
        R = fn(angle)
        np.testing.assert_allclose(R, Rotation.from_euler(axis, angle).as_matrix(), atol=1e-15)
        np.testing.assert_allclose(R, matrix_from_quat(quat_from_axis_angle(e, angle)), atol=1e-15)


def test_rot_z_rotates_x_axis_to_y_axis():
    np.testing.assert_allclose(rot_z(np.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(rot_x(np.pi / 2) @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(rot_y(np.pi / 2) @ [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], atol=1e-15)


# ---------------------------------------------------------------- homogeneous transforms
def test_homogeneous_and_inverse():
    """(2.2) builds [[R, d], [0, 1]]; (2.3) is its inverse."""
    R = rot_z(0.4) @ rot_x(-1.1) @ rot_y(2.0)
    d = np.array([0.3, -0.2, 1.5])
    H = homogeneous(R, d)
    np.testing.assert_array_equal(H[3], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(H[:3, :3], R)
    np.testing.assert_allclose(H[:3, 3], d)
    Hi = invert_homogeneous(H)
    np.testing.assert_allclose(Hi, np.linalg.inv(H), atol=1e-14)
    np.testing.assert_allclose(Hi @ H, np.eye(4), atol=1e-14)
    np.testing.assert_allclose(Hi[:3, 3], -R.T @ d, atol=1e-15)
    with pytest.raises(ValueError):
        invert_homogeneous(np.eye(3))


# ---------------------------------------------------------------- quaternion <-> matrix
def test_matrix_from_quat_matches_scipy():
    """Corrected (3.10b) equals SciPy's matrix for [w, x, y, z] reordered to [x, y, z, w]."""
    q = random_quats(200)
    R = matrix_from_quat(q)
    R_ref = Rotation.from_quat(quat_to_xyzw(q)).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-14)
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-14
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)


def test_matrix_from_quat_normalises_and_is_sign_invariant():
    q = random_quats(1)[0]
    np.testing.assert_allclose(matrix_from_quat(3.7 * q), matrix_from_quat(q), atol=1e-15)
    np.testing.assert_allclose(matrix_from_quat(-q), matrix_from_quat(q), atol=1e-15)
    with pytest.raises(ValueError):
        matrix_from_quat(np.zeros(4))


def test_thesis_310b_as_printed_is_not_a_rotation():
    """Documents the erratum: (3.10b) as printed is not orthogonal for a generic r."""
    r0, r1, r2, r3 = random_quats(1, seed=7)[0]
    printed = np.array(
        [
            [2 * (r0**2 + r1**2) - 1, 2 * (r1 * r2 - r0 * r3), 2 * (r1 * r2 + r0 * r2)],
            [2 * (r1 * r2 + r0 * r3), 2 * (r0**2 + r2**2) - 1, 2 * (r1 * r2 + r0 * r2)],
            [2 * (r1 * r3 - r0 * r2), 2 * (r2 * r3 - r0 * r1), 2 * (r0**2 + r3**2) - 1],
        ]
    )
    assert np.abs(printed.T @ printed - np.eye(3)).max() > 1e-2
    # The diagonal and the (1,2), (2,1), (3,1) entries are right as printed.
    R = matrix_from_quat([r0, r1, r2, r3])
    for i, j in [(0, 0), (1, 1), (2, 2), (0, 1), (1, 0), (2, 0)]:
        assert R[i, j] == pytest.approx(printed[i, j], abs=1e-15)


def test_quat_from_matrix_round_trip_and_matches_scipy():
    q = random_quats(300)
    R = matrix_from_quat(q)
    q_back = quat_from_matrix(R)
    assert np.all(q_back[:, 0] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(q_back, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(q_back, q * np.sign(q[:, :1]), atol=1e-14)
    q_scipy = quat_from_xyzw(Rotation.from_matrix(R).as_quat(canonical=True))
    np.testing.assert_allclose(q_back, q_scipy, atol=1e-14)
    # Single matrix in, single quaternion out.
    assert quat_from_matrix(R[0]).shape == (4,)


@pytest.mark.parametrize(
    "R",
    [
        np.eye(3),
        rot_x(np.pi),
        rot_y(np.pi),
        rot_z(np.pi),
        matrix_from_quat([0.0, 1.0, 1.0, 0.0]),  # half-turn about (1, 1, 0)
        matrix_from_quat([0.0, 0.2, -0.5, 0.8]),  # half-turn about a generic axis
        matrix_from_quat([1e-9, 0.6, 0.0, 0.8]),  # almost a half-turn
        rot_z(np.pi - 1e-12) @ rot_x(1e-12),
        np.diag([1.0, -1.0, -1.0]),
    ],
)
def test_quat_from_matrix_robust_at_half_turns(R):
    """Shepperd's method also works where (3.10a)'s sign() choice fails (r0 ~ 0)."""
    q = quat_from_matrix(R)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(matrix_from_quat(q), R, atol=1e-12)


def test_quat_from_matrix_rejects_bad_shape():
    with pytest.raises(ValueError):
        quat_from_matrix(np.eye(4))


# ---------------------------------------------------------------- quaternion algebra
def test_quat_multiply_is_rotation_composition():
    """Hamilton product: R(a (x) b) = R(a) R(b), SciPy's a * b (3.8 with + cross term)."""
    a, b = random_quats(100, seed=1), random_quats(100, seed=2)
    ab = quat_multiply(a, b)
    np.testing.assert_allclose(
        matrix_from_quat(ab), matrix_from_quat(a) @ matrix_from_quat(b), atol=1e-14
    )
    ref = Rotation.from_quat(quat_to_xyzw(a)) * Rotation.from_quat(quat_to_xyzw(b))
    np.testing.assert_allclose(matrix_from_quat(ab), ref.as_matrix(), atol=1e-14)
    # Known values: i j = k, j i = -k.
    i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
    np.testing.assert_array_equal(quat_multiply(i, j), k)
    np.testing.assert_array_equal(quat_multiply(j, i), -k)


def test_thesis_38_as_printed_reverses_the_order():
    """Documents the erratum: (3.8) with '- r x rbar' equals the Hamilton rbar (x) r."""
    a, b = random_quats(2, seed=3)
    printed = np.concatenate(
        ([a[0] * b[0] - a[1:] @ b[1:]], a[0] * b[1:] + b[0] * a[1:] - np.cross(a[1:], b[1:]))
    )
    np.testing.assert_allclose(printed, quat_multiply(b, a), atol=1e-15)
    assert np.abs(printed - quat_multiply(a, b)).max() > 1e-3


def test_quat_conjugate_normalize_identity():
    q = random_quats(5, seed=4)
    np.testing.assert_allclose(
        quat_multiply(q, quat_conjugate(q)), np.broadcast_to(quat_identity(), q.shape), atol=1e-15
    )
    np.testing.assert_allclose(
        matrix_from_quat(quat_conjugate(q)),
        np.transpose(matrix_from_quat(q), (0, 2, 1)),
        atol=1e-14,
    )
    np.testing.assert_allclose(quat_normalize(2.5 * q), q, atol=1e-15)
    with pytest.raises(ValueError):
        quat_normalize([0.0, 0.0, 0.0, 0.0])


def test_quat_axis_angle_follows_37():
    q = quat_from_axis_angle([0.0, 0.0, 2.0], 0.8)
    np.testing.assert_allclose(q, [np.cos(0.4), 0.0, 0.0, np.sin(0.4)], atol=1e-15)
    with pytest.raises(ValueError):
        quat_from_axis_angle([0.0, 0.0, 0.0], 1.0)


def test_quat_align_sign():
    q = random_quats(50, seed=5)
    ref = random_quats(50, seed=6)
    out = quat_align_sign(q, ref)
    assert np.all(np.sum(out * ref, axis=1) >= 0.0)
    np.testing.assert_allclose(np.abs(out), np.abs(q))
    np.testing.assert_array_equal(quat_align_sign(-ref[0], ref[0]), ref[0])
    np.testing.assert_array_equal(quat_align_sign(ref[0], ref[0]), ref[0])


def test_xyzw_conversion_round_trip():
    q = random_quats(3, seed=8)
    np.testing.assert_array_equal(quat_from_xyzw(quat_to_xyzw(q)), q)
    np.testing.assert_array_equal(quat_to_xyzw([1.0, 2.0, 3.0, 4.0]), [2.0, 3.0, 4.0, 1.0])


def test_rotation_angle_between():
    R = matrix_from_quat(random_quats(1, seed=9)[0])
    axis = np.array([0.3, -0.4, 0.5])
    for angle in (0.0, 1e-9, 0.25, 1.0, 3.0, np.pi - 1e-9, np.pi):
        Rb = R @ matrix_from_quat(quat_from_axis_angle(axis, angle))
        assert rotation_angle_between(R, Rb) == pytest.approx(angle, abs=1e-12, rel=1e-7)
        assert rotation_angle_between(Rb, R) == pytest.approx(angle, abs=1e-12, rel=1e-7)
    # 2 pi - 1 is the angle 1 the other way round.
    Rb = R @ rot_x(2.0 * np.pi - 1.0)
    assert rotation_angle_between(R, Rb) == pytest.approx(1.0, abs=1e-12)


# ---------------------------------------------------------------- kinematics (3.12)-(3.14)
def test_omega_matrices_are_the_product_matrices():
    """Omega (3.13) q = q (x) [0, w]; the world matrix q -> [0, w] (x) q."""
    rng = np.random.default_rng(10)
    for q in random_quats(10, seed=11):
        w = rng.normal(size=3)
        w4 = np.concatenate(([0.0], w))
        np.testing.assert_allclose(omega_matrix_body(w) @ q, quat_multiply(q, w4), atol=1e-15)
        np.testing.assert_allclose(omega_matrix_world(w) @ q, quat_multiply(w4, q), atol=1e-15)
        np.testing.assert_array_equal(omega_matrix(w), omega_matrix_body(w))
        for M in (omega_matrix_body(w), omega_matrix_world(w)):
            np.testing.assert_array_equal(M, -M.T)
        np.testing.assert_allclose(0.5 * omega_matrix_body(w) @ q, quat_rate_body(q, w))
        np.testing.assert_allclose(0.5 * omega_matrix_world(w) @ q, quat_rate_world(q, w))


def test_omega_matrix_matches_thesis_313_entries():
    wx, wy, wz = 0.1, -0.2, 0.3
    expected = np.array([[0, -wx, -wy, -wz], [wx, 0, wz, -wy], [wy, -wz, 0, wx], [wz, wy, -wx, 0]])
    np.testing.assert_array_equal(omega_matrix([wx, wy, wz]), expected)


def test_quat_rate_body_matches_finite_difference():
    """q(t) = q0 (x) exp(w_b t) rotates with body rate w_b: R_dot = R [w_b]x."""
    q0 = random_quats(1, seed=12)[0]
    w_b = np.array([0.4, -1.3, 0.7])
    t, h = 0.37, 1e-6
    q = quat_multiply(q0, quat_exp(w_b, t))
    dq = (quat_multiply(q0, quat_exp(w_b, t + h)) - quat_multiply(q0, quat_exp(w_b, t - h))) / (
        2 * h
    )
    np.testing.assert_allclose(quat_rate_body(q, w_b), dq, atol=1e-9)
    R = matrix_from_quat(q)
    dR = (matrix_from_quat(q + h * dq) - matrix_from_quat(q - h * dq)) / (2 * h)
    np.testing.assert_allclose(dR, R @ skew(w_b), atol=1e-8)


def test_quat_rate_world_matches_finite_difference_and_body_form():
    """q(t) = exp(w t) (x) q0 rotates with world rate w: R_dot = [w]x R, w_b = R^T w."""
    q0 = random_quats(1, seed=13)[0]
    w = np.array([-0.9, 0.2, 1.1])
    t, h = 0.81, 1e-6
    q = quat_multiply(quat_exp(w, t), q0)
    dq = (quat_multiply(quat_exp(w, t + h), q0) - quat_multiply(quat_exp(w, t - h), q0)) / (2 * h)
    np.testing.assert_allclose(quat_rate_world(q, w), dq, atol=1e-9)
    R = matrix_from_quat(q)
    np.testing.assert_allclose(quat_rate_body(q, R.T @ w), quat_rate_world(q, w), atol=1e-15)
    assert np.abs(quat_rate_body(q, w) - quat_rate_world(q, w)).max() > 1e-2


def test_object_in_moving_camera_rate():
    """Static object, camera turning with w_c (camera frame): r_c^o' = -1/2 [0, w_c] (x) r_c^o.

    R_c^o(t) = R_0^c(t)^T R_0^o with R_0^c(t) = R_0^c(0) exp([w_c]x t).
    """
    q_0c = random_quats(1, seed=14)[0]
    q_0o = random_quats(1, seed=15)[0]
    w_c = np.array([0.5, 0.8, -0.6])

    def r_co(t: float) -> np.ndarray:
        q_cam = quat_multiply(q_0c, quat_exp(w_c, t))
        return quat_multiply(quat_conjugate(q_cam), q_0o)

    t, h = 0.2, 1e-6
    dq = (r_co(t + h) - r_co(t - h)) / (2 * h)
    np.testing.assert_allclose(quat_rate_world(r_co(t), -w_c), dq, atol=1e-9)
    np.testing.assert_allclose(0.5 * omega_matrix_world(-w_c) @ r_co(t), dq, atol=1e-9)


def test_one_matrix_and_a_batch_give_the_same_quaternion_and_angle() -> None:
    """The scalar path of quat_from_matrix (one 3x3) equals the broadcasting one, and
    rotation_angle_between is the rotation-vector norm of Ra^T Rb, half turns included."""
    from scipy.spatial.transform import Rotation

    from models.rotations import quat_from_matrix, rotation_angle_between

    rots = Rotation.random(300, random_state=7)
    R = rots.as_matrix()
    half_turns = Rotation.from_rotvec(np.pi * np.eye(3)).as_matrix()
    R = np.concatenate([R, half_turns, np.eye(3)[None]])
    batch = quat_from_matrix(R)
    one = np.array([quat_from_matrix(r) for r in R])
    np.testing.assert_allclose(one, batch, atol=1e-15)
    for a, b in zip(R[:-1], R[1:], strict=True):
        expected = np.linalg.norm(Rotation.from_matrix(a.T @ b).as_rotvec())
        assert rotation_angle_between(a, b) == pytest.approx(expected, abs=1e-9)
