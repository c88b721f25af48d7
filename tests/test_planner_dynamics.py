"""The planner's cheap torque expressions against pinocchio's RNEA."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from models.params import LIMITS
from models.robot import Robot
from services.planner.dynamics import TorqueModel


@pytest.fixture(scope="module")
def models() -> tuple[TorqueModel, Robot]:
    return TorqueModel(), Robot()


def test_static_torque_is_rnea_at_zero_velocity(models) -> None:
    """D(q) u + g(q) of (4.33) equals RNEA(q, 0, u) on random states."""
    tm, robot = models
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-1, 1, 7) * np.asarray(LIMITS.q_max)
        u = rng.normal(0, 2, 7)
        ref = pin.rnea(robot.model, robot.data, q, np.zeros(7), u)
        assert np.allclose(np.asarray(tm.static(q, u)).ravel(), ref, atol=1e-9)


def test_full_torque_is_rnea(models) -> None:
    """D u + C qd + g of (4.31) equals the full RNEA, Coriolis included."""
    tm, robot = models
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(-1, 1, 7) * np.asarray(LIMITS.q_max)
        qd = rng.uniform(-1, 1, 7) * np.asarray(LIMITS.qd_max)
        u = rng.normal(0, 2, 7)
        ref = pin.rnea(robot.model, robot.data, q, qd, u)
        assert np.allclose(np.asarray(tm.full(q, qd, u)).ravel(), ref, atol=1e-9)


def test_static_expression_is_small(models) -> None:
    """The point of the module: far fewer SX nodes than the explicit D(q) and g(q)."""
    tm, _ = models
    assert tm.static.n_nodes() < 5000
