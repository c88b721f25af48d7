"""Closed-form IK (models.ik) against pinocchio's forward kinematics as the independent
model: round trips, every branch, the arm angle, the feasible arm-angle intervals, the
reach boundary and the input checks."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from models import ik
from models.errors import ModelError
from models.params import ARM, LIMITS
from models.robot import Robot

RNG_SEED = 20261212
Q_MAX = np.asarray(LIMITS.q_max)
TOL = 1e-9


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def _random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-Q_MAX, Q_MAX, size=(n, 7))


def _pose_error(H: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """(position error [m], rotation error [rad]) of pose H against target."""
    return (float(np.linalg.norm(H[:3, 3] - target[:3, 3])),
            float(np.linalg.norm(pin.log3(target[:3, :3] @ H[:3, :3].T))))


def _assert_reaches(robot: Robot, q: np.ndarray, target: np.ndarray, frame: str) -> None:
    pos, rot = _pose_error(robot.fk(q, frame), target)
    assert pos <= TOL and rot <= TOL, (pos, rot, q)
    assert np.all(np.abs(q) <= Q_MAX), q


def _branch(q: np.ndarray) -> tuple[int, int, int]:
    return tuple(int(v) for v in np.where(q[[3, 1, 5]] > 0, 1, -1))


def test_wrist_and_shoulder_points_are_exact(robot: Robot) -> None:
    """The offsets d1, d3, d5 lie along joint axes: S does not move with q1..q7, W not
    with q5..q7, and W - S = R_0^3 [-l_ew sin q4, 0, l_se + l_ew cos q4] exactly."""
    rng = np.random.default_rng(RNG_SEED)
    l_se, l_ew = ARM.l2 + ARM.l3, ARM.l4 + ARM.l5
    for q in _random_q(rng, 50):
        H7 = robot.fk(q, "link7")
        W = H7[:3, 3] - ARM.l6 * H7[:3, 2]
        q_other = q.copy()
        q_other[4:] = rng.uniform(-Q_MAX[4:], Q_MAX[4:])
        H7_other = robot.fk(q_other, "link7")
        np.testing.assert_allclose(H7_other[:3, 3] - ARM.l6 * H7_other[:3, 2], W, atol=1e-12)
        H2 = robot.fk(q, "link2")
        S = H2[:3, 3] + ARM.d1 * H2[:3, 2]  # origin of frame 2 shifted back along axis 2
        np.testing.assert_allclose(S, [0.0, 0.0, ARM.l0 + ARM.l1], atol=1e-12)
        R03 = robot.fk(q, "link3")[:3, :3]
        v3 = np.array([-l_ew * np.sin(q[3]), 0.0, l_se + l_ew * np.cos(q[3])])
        np.testing.assert_allclose(W - S, R03 @ v3, atol=1e-12)


@pytest.mark.parametrize("frame", ["hand", "flange", "camera", "link7"])
def test_round_trip_solve_fk(robot: Robot, frame: str) -> None:
    rng = np.random.default_rng(RNG_SEED + 1)
    for q in _random_q(rng, 150):
        target = robot.fk(q, frame)
        _assert_reaches(robot, ik.solve(target, frame), target, frame)
        q_ref = rng.uniform(-Q_MAX, Q_MAX)
        _assert_reaches(robot, ik.solve(target, frame, q_ref=q_ref), target, frame)


def test_solve_nearest_q_ref_returns_q_ref(robot: Robot) -> None:
    rng = np.random.default_rng(RNG_SEED + 2)
    for q in _random_q(rng, 300):
        q_sol = ik.solve(robot.fk(q, "hand"), "hand", q_ref=q)
        np.testing.assert_allclose(q_sol, q, atol=TOL, rtol=0.0)


def test_solve_picks_nearest_branch(robot: Robot) -> None:
    """A q_ref near one branch's solution gets that branch back."""
    rng = np.random.default_rng(RNG_SEED + 3)
    for q in _random_q(rng, 40):
        target = robot.fk(q, "hand")
        for row in ik.all_solutions(target, "hand", ik.arm_angle(q)):
            q_sol = ik.solve(target, "hand", q_ref=row + 1e-3)
            assert np.abs(q_sol - row).max() < 1e-2


def test_all_solutions_reach_target_within_limits(robot: Robot) -> None:
    rng = np.random.default_rng(RNG_SEED + 4)
    counts = []
    for q in _random_q(rng, 60):
        target = robot.fk(q, "hand")
        for psi in (ik.arm_angle(q), rng.uniform(-np.pi, np.pi)):
            rows = ik.all_solutions(target, "hand", arm_angle=psi)
            counts.append(len(rows))
            assert len({_branch(row) for row in rows}) == len(rows) <= 8
            for row in rows:
                _assert_reaches(robot, row, target, "hand")
        # q itself is one of the solutions at its own arm angle
        rows = ik.all_solutions(target, "hand", arm_angle=ik.arm_angle(q))
        assert np.abs(rows - q).max(axis=1).min() <= TOL
    assert max(counts) >= 2  # the branches are really found, not just one


def test_every_branch_reaches_target_without_limits(robot: Robot) -> None:
    """All 8 branches (before the limit filter) are solutions of the pose equations."""
    rng = np.random.default_rng(RNG_SEED + 5)
    for q in _random_q(rng, 30):
        target = robot.fk(q, "flange")
        rows = ik._Arm(target, "flange").joints(np.full(8, rng.uniform(-np.pi, np.pi)))
        assert sorted(_branch(row) for row in rows) == sorted(ik.BRANCHES)
        for row in rows:
            pos, rot = _pose_error(robot.fk(row, "flange"), target)
            assert pos <= TOL and rot <= TOL


def test_arm_angle_inverts_all_solutions(robot: Robot) -> None:
    rng = np.random.default_rng(RNG_SEED + 6)
    for q in _random_q(rng, 60):
        target = robot.fk(q, "hand")
        for psi in rng.uniform(-np.pi, np.pi, 3):
            for row in ik.all_solutions(target, "hand", arm_angle=psi):
                assert abs(np.angle(np.exp(1j * (ik.arm_angle(row) - psi)))) <= TOL


def test_arm_angle_is_the_elbow_turn_about_s_w(robot: Robot) -> None:
    """Same psi on both q4 branches = same elbow point; psi = 0 elbow in the vertical
    plane through S and W, above the S-W line."""
    rng = np.random.default_rng(RNG_SEED + 7)
    for q in _random_q(rng, 30):
        target = robot.fk(q, "hand")
        frames4 = [robot.fk(row, "link4") for row in ik._Arm(target, "hand").joints(np.zeros(8))]
        elbows = [H4[:3, 3] + ARM.d3 * H4[:3, 2] for H4 in frames4]  # E on axes 3, 4, 5
        np.testing.assert_allclose(elbows, [elbows[0]] * 8, atol=1e-12)
        S = np.array([0.0, 0.0, ARM.l0 + ARM.l1])
        W = robot.fk(q, "link7")[:3, 3] - ARM.l6 * robot.fk(q, "link7")[:3, 2]
        normal = np.cross(W - S, [0.0, 0.0, 1.0])
        e = elbows[0] - S
        assert abs(e @ normal) < 1e-9 * np.linalg.norm(normal)
        u = (W - S) / np.linalg.norm(W - S)
        assert (e - (e @ u) * u)[2] >= 0.0


def test_feasible_intervals_inside_respect_limits_outside_do_not(robot: Robot) -> None:
    rng = np.random.default_rng(RNG_SEED + 8)
    checked_outside = 0
    for q in _random_q(rng, 40):
        target = robot.fk(q, "hand")
        intervals = ik.feasible_arm_angles(target, "hand")
        assert set(intervals) == set(ik.BRANCHES)
        own = intervals[_branch(q)]
        assert ((own[:, 0] <= ik.arm_angle(q) + TOL) & (ik.arm_angle(q) - TOL <= own[:, 1])).any()
        for branch, iv in intervals.items():
            assert np.all(iv[:, 1] > iv[:, 0]) and np.all(iv[1:, 0] > iv[:-1, 1])
            for lo, hi in iv:
                for psi in np.concatenate([rng.uniform(lo, hi, 5), [lo, hi]]):
                    rows = ik.all_solutions(target, "hand", arm_angle=psi)
                    assert branch in {_branch(row) for row in rows}, (branch, psi, lo, hi)
                for end, side in ((lo, -1.0), (hi, 1.0)):
                    if abs(end) == np.pi:
                        continue  # psi = +-pi is not a limit, the circle goes on
                    rows = ik.all_solutions(target, "hand", arm_angle=end + side * 1e-6)
                    assert branch not in {_branch(row) for row in rows}, (branch, end)
                    checked_outside += 1
    assert checked_outside > 50


def test_unreachable_far_target_carries_distance() -> None:
    l_reach = ARM.l2 + ARM.l3 + ARM.l4 + ARM.l5
    for x in (1.5, 3.0):
        target = np.eye(4)
        target[:3, 3] = (x, 0.2, 0.5)  # hand z along base z: W lies below the hand
        W = target[:3, 3] - (ARM.l_h + ARM.l7 + ARM.l6) * target[:3, 2]
        expected = np.linalg.norm(W - (0.0, 0.0, ARM.l0 + ARM.l1)) - l_reach
        with pytest.raises(ik.Unreachable) as info:
            ik.solve(target, "hand")
        assert isinstance(info.value, ValueError) and isinstance(info.value, ModelError)
        assert info.value.distance == pytest.approx(expected, abs=1e-12)
        assert info.value.limit_violation == 0.0


def test_unreachable_inside_joint4_limited_reach() -> None:
    """W too near S needs |q4| > 120 deg: the inner shell radius from the limit."""
    l_se, l_ew = ARM.l2 + ARM.l3, ARM.l4 + ARM.l5
    r_in = np.sqrt(l_se**2 + l_ew**2 + 2 * l_se * l_ew * np.cos(Q_MAX[3]))
    target = np.eye(4)
    target[:3, 3] = (0.2, 0.0, ARM.l0 + ARM.l1 + ARM.l6 + ARM.l7)  # flange: W = S + 0.2 x
    with pytest.raises(ik.Unreachable) as info:
        ik.solve(target, "flange")
    assert info.value.distance == pytest.approx(r_in - 0.2, abs=1e-12)


def test_unreachable_by_joint_limits_only(robot: Robot) -> None:
    """W inside the shell but every arm angle of every branch breaks a limit."""
    rng = np.random.default_rng(RNG_SEED + 9)
    found = 0
    for _ in range(400):
        q = rng.uniform(-Q_MAX, Q_MAX)
        target = robot.fk(q, "flange")
        # turn the flange about its own x axis: W moves, so place it back
        turn = np.eye(4)
        turn[:3, :3] = pin.exp3(np.array([rng.uniform(-np.pi, np.pi), 0.0, 0.0]))
        turned = target @ turn
        turned[:3, 3] += (turned[:3, 2] - target[:3, 2]) * (ARM.l6 + ARM.l7)
        if not all(len(iv) == 0 for iv in ik.feasible_arm_angles(turned, "flange").values()):
            continue
        with pytest.raises(ik.Unreachable) as info:
            ik.solve(turned, "flange")
        assert callable(info.value._limit_violation)  # not sampled (~50 ms) until read
        assert info.value.distance == 0.0 and info.value.limit_violation > 0.0
        found += 1
        if found == 3:
            break
    assert found == 3


@pytest.mark.parametrize("bad", [
    np.full((4, 4), np.nan),
    np.diag([1.1, 1.0, 1.0, 1.0]),  # not orthonormal
    np.diag([-1.0, 1.0, 1.0, 1.0]),  # a reflection, det -1
    np.eye(3),  # not 4x4
    np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]]),  # last row not [0, 0, 0, 1]
])
def test_bad_target_raises(bad: np.ndarray) -> None:
    target = np.array(bad, dtype=float)
    if target.shape == (4, 4) and np.isfinite(target).all():
        target[:3, 3] = (0.5, 0.0, 0.5)
    for call in (lambda: ik.solve(target), lambda: ik.all_solutions(target),
                 lambda: ik.feasible_arm_angles(target)):
        with pytest.raises(ik.IKError):
            call()


def test_bad_frame_q_ref_and_arm_angle_raise(robot: Robot) -> None:
    target = robot.fk(np.full(7, 0.3), "hand")
    with pytest.raises(ik.IKError, match="unknown frame"):
        ik.solve(target, "elbow")
    with pytest.raises(ik.IKError, match="q_ref"):
        ik.solve(target, q_ref=[0.0, np.nan, 0.0, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ik.IKError, match="q_ref"):
        ik.solve(target, q_ref=np.zeros(6))
    with pytest.raises(ik.IKError, match="arm_angle"):
        ik.all_solutions(target, arm_angle=np.inf)
    with pytest.raises(ik.IKError):
        ik.arm_angle([np.nan] * 7)
    target[0, 3] = np.inf
    with pytest.raises(ik.IKError, match="finite"):
        ik.solve(target)


def test_margin_keeps_every_joint_inside_the_shrunk_limits(robot: Robot) -> None:
    """solve(margin=m): exact pose, every |q_j| <= (1 - m) q_max_j; a target that needs a
    joint in the outer band is reachable without the margin and Unreachable with it."""
    rng = np.random.default_rng(RNG_SEED + 7)
    m = 0.05
    n_band = 0
    for q in _random_q(rng, 200):
        target = robot.fk(q, "hand")
        q_full = ik.solve(target, "hand", q)
        _assert_reaches(robot, q_full, target, "hand")
        try:
            q_m = ik.solve(target, "hand", q, margin=m)
        except ik.Unreachable as exc:
            n_band += 1
            assert exc.distance >= 0.0
            if exc.distance > 0.0:  # |q4| beyond the shrunk joint-4 limit for any psi
                assert abs(q_full[3]) > (1.0 - m) * Q_MAX[3]
                continue
            # no branch and arm angle stays inside the shrunk limits (sampled check)
            sols = [ik.all_solutions(target, "hand", psi, margin=m)
                    for psi in np.linspace(-np.pi, np.pi, 721)]
            assert all(len(s) == 0 for s in sols)
            continue
        _assert_reaches(robot, q_m, target, "hand")
        assert np.all(np.abs(q_m) <= (1.0 - m) * Q_MAX + 1e-12)
    assert 0 < n_band < 200
    with pytest.raises(ik.IKError, match="margin"):
        ik.solve(robot.fk(np.zeros(7), "hand"), margin=0.9)


def test_wrist_distance_is_the_shoulder_wrist_length(robot: Robot) -> None:
    rng = np.random.default_rng(RNG_SEED + 8)
    for q in _random_q(rng, 20):
        d = ik.wrist_distance(robot.fk(q, "hand"))
        # law of cosines on the elbow (Table A.1: upper arm 0.42 m, forearm 0.40 m)
        expected = np.sqrt(0.42**2 + 0.40**2 + 2 * 0.42 * 0.40 * np.cos(q[3]))
        assert d == pytest.approx(expected, abs=1e-12)
        assert ik.R_IN - 1e-12 <= d <= ik.R_OUT + 1e-12
