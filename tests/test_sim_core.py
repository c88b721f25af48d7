"""Simulation core without the bus: model/sim agreement, watchdog, determinism, resets,
command validation, joint limits and the object resting on its support."""

from __future__ import annotations

import numpy as np
import pytest

from models import grasp_object
from models.params import HAND, SCENARIO
from models.robot import Robot
from services.sim.core import TAU_RATED, CommandError, SimConfig, SimCore, SimError


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.fixture
def core():
    c = SimCore(SimConfig())
    yield c
    c.close()


def _gravity_steps(core: SimCore, robot: Robot, n: int) -> None:
    for _ in range(n):
        core.command_torque(robot.gravity(core.arm_state().q), core.step_index)
        core.step()


@pytest.mark.parametrize("start", ["a", "b"])
def test_gravity_compensation_holds_the_arm(core: SimCore, robot: Robot, start: str) -> None:
    """tau = g(q) of the model holds the sim's arm: drift < 1 mrad over 2 s."""
    q0 = np.asarray(SCENARIO.q0_a if start == "a" else SCENARIO.q0_b)
    core.reset(q0, grasp_object.random_object_pose(3))
    _gravity_steps(core, robot, 2000)
    s = core.arm_state()
    assert np.abs(s.q - q0).max() < 1e-3
    assert np.abs(s.qd).max() < 1e-2
    np.testing.assert_allclose(s.q_h, HAND.q_h0, atol=2e-3)  # fingers stay put


def test_uncompensated_arm_falls(core: SimCore) -> None:
    """Without gravity torque the arm moves: the drift test above can fail."""
    q0 = np.asarray(SCENARIO.q0_a)
    for _ in range(300):
        core.command_torque(np.zeros(7), core.step_index)
        core.step()
    assert np.abs(core.arm_state().q - q0).max() > 1e-2


def test_watchdog_holds_after_timeout_and_resumes(core: SimCore, robot: Robot) -> None:
    """No command for > 50 ms sim: hold (position stays); a new command resumes."""
    q0 = core.arm_state().q.copy()
    _gravity_steps(core, robot, 10)
    for _ in range(49):
        core.step()  # last command held, not yet stale
    assert not core.holding
    for _ in range(1000):
        core.step()
    assert core.holding
    assert core.counters["watchdog_holds"] == 1
    assert np.abs(core.arm_state().q - q0).max() < 5e-3  # held in place, not fallen
    core.command_torque(robot.gravity(core.arm_state().q), core.step_index)
    assert not core.holding


def test_watchdog_stops_a_falling_arm(core: SimCore) -> None:
    """Last command zero torque: the arm sags for 50 ms, then the hold stops it there."""
    core.command_torque(np.zeros(7), 0)
    for _ in range(60):
        core.step()
    assert core.holding
    q_hold = core.arm_state().q.copy()
    for _ in range(1500):
        core.step()
    assert np.abs(core.arm_state().q - q_hold).max() < 1e-2
    assert np.abs(core.arm_state().qd).max() < 1e-2


def test_lockstep_is_deterministic(robot: Robot) -> None:
    """Same seed and same commands give bit-identical states."""
    finals = []
    for _ in range(2):
        c = SimCore(SimConfig())
        c.reset(np.asarray(SCENARIO.q0_b), grasp_object.random_object_pose(11))
        rng = np.random.default_rng(5)
        for k in range(400):
            s = c.arm_state()
            c.command_torque(robot.gravity(s.q) + rng.normal(0, 2.0, 7), c.step_index)
            if k % 20 == 0:
                c.command_fingers([0, 0.3, 0.2, 0, 0, 0.3, 0.2])
            c.step()
        s = c.arm_state()
        H = c.truth().transform_object_to_base
        finals.append(np.concatenate([s.q, s.qd, s.q_h, H.ravel()]))
        c.close()
    np.testing.assert_array_equal(finals[0], finals[1])


def test_reset_restores_the_episode(core: SimCore, robot: Robot) -> None:
    H = grasp_object.random_object_pose(21)
    core.reset(np.asarray(SCENARIO.q0_a), H)
    for _ in range(100):
        core.command_torque(np.full(7, 3.0), core.step_index)
        core.step()
    core.reset(np.asarray(SCENARIO.q0_b), H)
    s = core.arm_state()
    assert core.step_index == 0
    np.testing.assert_allclose(s.q, SCENARIO.q0_b, atol=1e-12)
    np.testing.assert_allclose(s.qd, 0.0, atol=1e-12)
    np.testing.assert_allclose(core.truth().transform_object_to_base, H, atol=1e-9)
    with pytest.raises(SimError):
        core.reset(np.full(7, 3.0), H)  # outside the joint limits


@pytest.mark.parametrize("bad", [
    np.full(7, np.nan), np.zeros(6), np.r_[TAU_RATED[0] + 1.0, np.zeros(6)],
    [0, 0, 0, 0, 0, 0, np.inf],
])
def test_bad_torque_commands_are_rejected_and_counted(core: SimCore, bad) -> None:
    good = np.full(7, 1.0)
    core.command_torque(good, 0)
    with pytest.raises(CommandError):
        core.command_torque(bad, 0)
    assert core.counters["torque_rejected"] == 1
    np.testing.assert_array_equal(core.tau_command, good)  # last good command kept


def test_stale_torque_command_is_rejected(core: SimCore) -> None:
    core.step()
    core.step()
    with pytest.raises(CommandError, match="stale"):
        core.command_torque(np.zeros(7), 0)
    assert core.counters["torque_stale"] == 1


def test_bad_finger_commands_are_rejected(core: SimCore) -> None:
    with pytest.raises(CommandError):
        core.command_fingers([np.nan] * 7)
    with pytest.raises(CommandError):
        core.command_fingers([0.0] * 3)
    assert core.counters["finger_rejected"] == 2


def test_joint_limits_are_enforced(core: SimCore) -> None:
    """A large constant torque drives joint 7 into its limit, not through it."""
    q0 = np.asarray(SCENARIO.q0_a)
    core.reset(q0, grasp_object.random_object_pose(0))
    robot = Robot()
    limit = np.deg2rad(175.0)
    for _ in range(3000):
        tau = robot.gravity(core.arm_state().q)
        tau[6] += 10.0
        core.command_torque(tau, core.step_index)
        core.step()
    assert core.arm_state().q[6] <= limit + np.deg2rad(0.5)
    assert core.arm_state().q[6] > limit - np.deg2rad(2.0)


def test_object_rests_on_its_support(core: SimCore, robot: Robot) -> None:
    """The placed object settles: it stays where it was put (< 1 mm) and touches the support."""
    H = grasp_object.random_object_pose(8)
    core.reset(np.asarray(SCENARIO.q0_a), H)
    _gravity_steps(core, robot, 500)
    truth = core.truth()
    assert truth.object_on_support
    assert np.linalg.norm(truth.transform_object_to_base[:3, 3] - H[:3, 3]) < 1e-3
    assert not truth.contacts


def test_flexible_joints_hold_under_gravity_compensation(robot: Robot) -> None:
    """With motor-side dynamics (2.15)-(2.17) on, tau_d = g(q) still holds the arm."""
    c = SimCore(SimConfig(flexible_joints=True))
    try:
        q0 = np.asarray(SCENARIO.q0_a)
        c.reset(q0, grasp_object.random_object_pose(2))
        _gravity_steps(c, robot, 1000)
        s = c.arm_state()
        assert np.abs(s.q - q0).max() < 1e-3
        # the measured torque is the spring torque K (theta - q), close to g(q)
        np.testing.assert_allclose(s.tau_measured, robot.gravity(s.q), atol=0.5)
    finally:
        c.close()
