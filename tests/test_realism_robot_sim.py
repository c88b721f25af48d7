"""Joint friction in the PyBullet sim (issue 13, item 2): a joint driven by a constant
torque runs slower with friction than without, and settles at the velocity the friction
model predicts; the closed loop with flexible joints, friction and compensation."""

from __future__ import annotations

import numpy as np
import pytest

from models import grasp_object
from models.params import ARM_CONTROL, SCENARIO
from models.realism import Realism
from models.robot import Robot
from services.controller.core import ControllerCore
from services.sim.core import SimConfig, SimCore
from services.sim.friction import steady_velocity
from tests.controller_plans import joint_move_plan

Q0 = np.asarray(SCENARIO.q0_a)
Q1 = Q0 + np.deg2rad([20.0, 15.0, -10.0, 20.0, 15.0, -20.0, 30.0])
IDEAL = Realism.ideal()
TRUE = IDEAL.robot.true_friction()
K_TAU = np.asarray(ARM_CONTROL.k_tau)
# joints 1-6 held at q0 (gains of tests/test_sim_grasp.py), joint 7 driven
KP = np.array([600.0, 600.0, 300.0, 300.0, 60.0, 40.0, 0.0])  # [N m/rad]
KD = np.array([50.0, 50.0, 25.0, 25.0, 5.0, 3.0, 0.0])  # [N m s/rad]


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def _drive_joint7(realism: Realism, robot: Robot, torque: float, steps: int) -> np.ndarray:
    """qd_7 [rad/s] per step under g(q) + hold of joints 1-6 + ``torque`` on joint 7.

    The sim's dynamics are the model's (no inertia mismatch), so g(q) cancels gravity
    and, with joints 1-6 still, D_77 does not depend on q_7: in steady motion all of
    ``torque`` goes into friction."""
    sim = SimCore(SimConfig(realism=realism))
    try:
        sim.reset(Q0, grasp_object.random_object_pose(1))
        out = []
        for _ in range(steps):
            s = sim.arm_state()
            tau = robot.gravity(s.q) + KP * (Q0 - s.q) - KD * s.qd
            tau[6] += torque
            sim.command_torque(tau, sim.step_index)
            sim.step()
            out.append(sim.arm_state().qd[6])
        return np.array(out)
    finally:
        sim.close()


def test_rigid_joint_with_friction_settles_at_the_predicted_velocity(robot: Robot) -> None:
    """0.6 N m on joint 7 (F_c = F_v = 0.4): without friction it accelerates freely
    (measured 2.96 rad/s after 0.1 s), with friction it settles at f^-1(0.6) = 0.5 rad/s
    (time constant D_77 / F_v ~ 0.05 s; after 0.6 s within 0.5 %, measured 0.016 %)."""
    torque = 0.6
    free = _drive_joint7(IDEAL, robot, torque, 100)
    rubbed = _drive_joint7(IDEAL.with_on("robot.friction"), robot, torque, 600)
    v_star = float(steady_velocity(TRUE, np.full(7, torque))[6])
    assert v_star == pytest.approx(0.5, abs=1e-9)
    assert free[-1] > 2.0 and rubbed[99] < 0.5 * free[-1]
    assert np.all(np.diff(rubbed) > -1e-6)  # no overshoot, no chatter
    assert rubbed[-1] == pytest.approx(v_star, rel=5e-3)


def test_flexible_joint_with_motor_friction_runs_slower(robot: Robot) -> None:
    """With flexible joints the friction acts on the motor side: the same torque drives
    joint 7 slower than without friction (measured after 0.3 s: 0.135 against 0.317
    rad/s; the steady value f^-1((E + K_tau) tau) is checked without PyBullet in
    tests/test_sim_flexible.py, its time constant here is ~1.4 s)."""
    flex = IDEAL.with_on("robot.flexible_joints")
    free = _drive_joint7(flex, robot, 0.2, 300)
    rubbed = _drive_joint7(flex.with_on("robot.friction"), robot, 0.2, 300)
    assert free[-1] > 0.2
    assert 0.0 < rubbed[-1] < 0.5 * free[-1]


def _track(sim_realism: Realism, ctrl_realism: Realism, robot: Robot,
           duration: float = 1.0) -> float:
    """Max |q - q_d| [rad] along a 1 s move Q0 -> Q0 + (Q1 - Q0) / 2 and 0.3 s after it."""
    sim = SimCore(SimConfig(realism=sim_realism))
    core = ControllerCore.from_realism(ctrl_realism.robot, robot=robot)
    try:
        sim.reset(Q0, grasp_object.random_object_pose(1), seed=3)
        core.set_plan(joint_move_plan(Q0, 0.5 * (Q0 + Q1), 0.1, duration))
        worst = 0.0
        for _ in range(int((duration + 0.4) * 1000)):
            s = sim.arm_state()
            cmd = core.on_joint_state(sim.time, s.q, s.qd, s.q_h)
            sim.command_torque(cmd.tau, sim.step_index)
            sim.step()
            worst = max(worst, float(np.abs(core.last_tracking_error).max()))
        assert core.counters["torque_saturated"] == 0
        return worst
    finally:
        sim.close()


def test_inner_loop_model_tracks_the_flexible_sim(robot: Robot) -> None:
    """Flexible sim: the controller with the (2.19) inertia D + (E + K_tau)^-1 B tracks
    within 0.5 mrad (measured 0.18); the rigid-model controller on the same sim lags by
    more than 20 mrad (measured 170: its gains act on a 10x too small inertia at joints
    3 and 5)."""
    flex = IDEAL.with_on("robot.flexible_joints")
    assert _track(flex, flex, robot) < 5e-4
    assert _track(flex, IDEAL, robot) > 2e-2


def test_friction_compensation_reduces_the_tracking_error(robot: Robot) -> None:
    """Flexible sim with motor friction: compensating the nominal model (0.8 x true)
    cuts the tracking error at least in half (measured 0.71 -> 0.27 mrad); everything
    of the robot part on (also the inertia mismatch) still tracks within 1.5 mrad
    (measured 1.01 at joint 6 and 0.73 at joint 7: the hand's mass and COM errors; 0.73
    and 0.26 with the masses alone, before the COMs were perturbed)."""
    flex = IDEAL.with_on("robot.flexible_joints")
    sim = flex.with_on("robot.friction")
    without = _track(sim, flex, robot)
    with_comp = _track(sim, flex.with_on("robot.friction_compensation"), robot)
    assert with_comp < 0.5 * without
    on = IDEAL.with_on(*(f"robot.{s}" for s in IDEAL.robot.SWITCHES))
    assert _track(on, on, robot) < 1.5e-3
