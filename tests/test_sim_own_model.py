"""The sim's own model (services.sim.own_model) against the physics PyBullet simulates.

PyBullet's own inverse dynamics keeps the tree of its first call, so it misses a
``changeDynamics`` made after that call; the sim's model must not. The reference here
is PyBullet's forward dynamics, one semi-implicit step from rest: qd(dt) = dt qdd, so a
torque of g(q) must leave the arm at rest and g(q) + D(q) a must give it the
acceleration a, for the body the world simulates after any sequence of inertial scales
and centres of mass.
"""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pytest

from models import grasp_object as obj
from models.params import HAND, SCENARIO, TIME_STEP
from models.robot import Robot
from services.sim import robot_assets as ra
from services.sim.own_model import OwnArmModel
from services.sim.world import INERTIAL_LINKS, World

Q0 = np.asarray(SCENARIO.q0_a)
Q1 = Q0 + np.deg2rad([20.0, 15.0, -10.0, 20.0, 15.0, -20.0, 30.0])
POSE = obj.random_object_pose(2)
SCALES = {n: (1.15 - 0.03 * k, 0.9 + 0.02 * k) for k, n in enumerate(INERTIAL_LINKS)}
OFFSETS = {n: (0.003 + 0.0005 * k, -0.004 + 0.001 * (k % 3), 0.008 - 0.0007 * k)
           for k, n in enumerate(INERTIAL_LINKS)}
ACCEL = np.array([0.8, -0.5, 0.6, -0.7, 0.9, -0.4, 1.0])  # [rad/s^2]


def _acceleration(world: World, q: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """qdd [rad/s^2] PyBullet gives the arm at rest at q under tau [N m] (one step)."""
    world.reset(q, np.asarray(HAND.q_h0), POSE)
    world.set_arm_torque(tau)
    world.step()
    return world.arm_state()[1] / TIME_STEP


@pytest.fixture
def world():
    w = World(renderer="tiny")
    yield w
    w.close()


def _check_against_physics(world: World, q: np.ndarray) -> None:
    world.reset(q, np.asarray(HAND.q_h0), POSE)
    inertia, bias = world.arm_dynamics(q, np.zeros(7))
    g = world.gravity_torque(q)
    np.testing.assert_allclose(bias, g, rtol=0, atol=1e-12)
    # [rad/s^2] measured residuals up to 4e-3 (the finger motors hold the fingers as
    # constraints of bounded force, the model as rigid); the previous body's model
    # gives 0.11-2.8 (measured), asserted below
    assert np.abs(_acceleration(world, q, g)).max() < 1e-2
    np.testing.assert_allclose(_acceleration(world, q, g + inertia @ ACCEL), ACCEL,
                               rtol=0, atol=1e-2)


@pytest.mark.parametrize("q", [Q0, Q1], ids=["q0_a", "q1"])
def test_the_own_model_is_the_simulated_body_after_scales_and_coms(world, q) -> None:
    """Nominal, then scales set after a first evaluation (what PyBullet's cached tree
    misses), then moved COMs, then back to nominal: each time g(q) holds the arm and
    g + D a accelerates it by a, and the nominal body's g(q) is the controller's."""
    _check_against_physics(world, q)
    np.testing.assert_allclose(world.gravity_torque(q), Robot().gravity(q), atol=1e-7)
    g_nominal = world.gravity_torque(q)
    world.set_inertial_scales(SCALES)
    _check_against_physics(world, q)
    g_scaled = world.gravity_torque(q)
    assert np.abs(g_scaled - g_nominal).max() > 0.5  # [N m] the scales matter
    assert np.abs(_acceleration(world, q, g_nominal)).max() > 0.5  # and are seen
    world.set_com_offsets(OFFSETS)
    _check_against_physics(world, q)
    assert np.abs(world.gravity_torque(q) - g_scaled).max() > 0.1
    assert np.abs(_acceleration(world, q, g_scaled)).max() > 0.5
    world.set_com_offsets(None)
    world.set_inertial_scales({})
    _check_against_physics(world, q)
    np.testing.assert_array_equal(world.gravity_torque(q), g_nominal)


def test_pybullets_cached_inverse_dynamics_misses_a_later_mass_change(world) -> None:
    """The reason for the own model (module docstring), kept as a check: should a
    PyBullet release fix its cache, this fails and the note in own_model is out of date."""
    world.reset(Q1, np.asarray(HAND.q_h0), POSE)
    c = world.client
    n = len(world._movable)
    pos = [float(s[0]) for s in pb.getJointStates(world.robot, world._movable,
                                                  physicsClientId=c)]
    before = pb.calculateInverseDynamics(world.robot, pos, [0.0] * n, [0.0] * n,
                                         physicsClientId=c)
    world.set_inertial_scales({"iiwa_link_3": (1.2, 1.0)})
    after = pb.calculateInverseDynamics(world.robot, pos, [0.0] * n, [0.0] * n,
                                        physicsClientId=c)
    assert before == after
    assert np.abs(world.gravity_torque(Q1) - Robot().gravity(Q1)).max() > 0.1


def test_episode_description_scales_and_moves_only_the_named_bodies() -> None:
    """Masses and principal inertias times their scales, COMs plus their offsets; every
    other body unchanged; an unknown link raises."""
    nominal = ra.com_description(ra.com_offsets_key(None))
    desc = ra.episode_description(ra.com_offsets_key(OFFSETS), SCALES)
    for a, b in zip(nominal.links, desc.links, strict=True):
        if a.name not in INERTIAL_LINKS:
            assert a == b
            continue
        s_m, s_i = SCALES[a.name]
        assert b.body.mass == pytest.approx(a.body.mass * s_m, rel=1e-15)
        np.testing.assert_allclose(b.body.inertia, np.multiply(a.body.inertia, s_i),
                                   rtol=1e-15)
        np.testing.assert_allclose(b.body.com, np.add(a.body.com, OFFSETS[a.name]),
                                   atol=1e-17)
    with pytest.raises(ValueError):
        ra.episode_description(ra.com_offsets_key(None), {"iiwa_link_0": (1.0, 1.0)})
    model = OwnArmModel(desc)
    assert model.model.nq == 15
