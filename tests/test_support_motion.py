"""The sim's moving support (issue 17, services/sim/support_motion.py): the support, a
kinematic mass-0 body, carries the object through real friction contacts along D(t);
the object is not placed by hand. The still task adds no PyBullet call; a reset puts
the support back at rest; the truth carries the object's twist and the support's pose;
``object_knocked`` is judged on the support; a bad ``--motion`` is refused at start-up.

Slip measured here (object against D(t) @ H(0), seed 3): linear 5 cm/s, 2 s: 0.22 mm;
turntable 0.10 m/s, 1.5 s: 0.92 mm and 0.21 deg. Without the support's twist (only its
pose reset every step) the support slides away under the object: 25 mm behind at
0.5 s, the full path.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb
import pytest

from common.bus import MemoryNetwork
from models import grasp_object
from models.motion import MotionError, episode_task, parse_motion
from models.params import TIME_STEP
from models.rotations import rotation_angle_between
from schemas import topics
from schemas.perception import GroundTruth
from services.sim.__main__ import parser
from services.sim.core import SimConfig, SimCore, start_configuration
from services.sim.node import NodeConfig, SimNode
from services.sim.safety import SafetyMonitor, StepTruth
from services.sim.support_motion import SupportMotion, ground_truth_motion
from services.sim.world import World

SEED = 3
H_MEET = grasp_object.random_object_pose(SEED)


def _core(motion: str) -> SimCore:
    core = SimCore(SimConfig(renderer="tiny", camera_scale=0.1, motion=motion))
    core.reset(start_configuration("a"), H_MEET, seed=SEED)
    return core


def _run(core: SimCore, seconds: float) -> None:
    for _ in range(int(round(seconds / TIME_STEP))):
        core.step()


def _errors(core: SimCore, H_start: np.ndarray) -> tuple[float, float]:
    """(position [m], rotation [rad]) of the object from D(t) @ H(0)."""
    want = core.motion.displacement(core.time, H_start[:2, 3]) @ H_start
    H = core.world.transform_object_to_base()
    return (float(np.linalg.norm(H[:3, 3] - want[:3, 3])),
            rotation_angle_between(H[:3, :3], want[:3, :3]))


@pytest.fixture(scope="module")
def linear() -> dict:
    """A linear task at 5 cm/s, 2 s of sim: what the tests of that run read."""
    core = _core("linear:0.05:30")
    H_start = core.world.transform_object_to_base()
    _run(core, 2.0)
    out = {"core": core, "H_start": H_start, "errors": _errors(core, H_start),
           "truth": core.truth(), "events": core.take_safety_events()}
    yield out
    core.close()


def test_the_object_starts_where_the_path_brings_it_to_the_reset_pose(linear: dict) -> None:
    core, H_start = linear["core"], linear["H_start"]
    assert np.allclose(H_start, core.motion.start_transform(H_MEET), atol=1e-9)
    assert np.linalg.norm(H_start[:2, 3] - H_MEET[:2, 3]) == pytest.approx(0.05 * 6.0)


def test_the_carried_object_follows_the_linear_path_on_the_support(linear: dict) -> None:
    core, truth = linear["core"], linear["truth"]
    position, rotation = linear["errors"]
    assert position < 2e-3 and rotation < math.radians(0.5), (position, rotation)
    assert np.linalg.norm(core.world.transform_object_to_base()[:2, 3]
                          - linear["H_start"][:2, 3]) == pytest.approx(0.10, abs=2e-3)
    # real contact, not placed by hand: PyBullet moves the object at the support's speed
    assert truth.object_on_support
    v_support, _ = core.support_motion.twist(core.time)
    assert np.linalg.norm(truth.obj_linear_velocity - v_support) < 2e-3  # [m/s]
    assert np.linalg.norm(truth.obj_angular_velocity) < 1e-2  # [rad/s]


def test_a_carried_object_is_not_knocked(linear: dict) -> None:
    assert linear["core"].safety.counts["object_knocked"] == 0
    assert not [e for e in linear["events"] if e.kind == "object_knocked"]


def test_the_truth_of_a_moving_task_carries_the_twist_and_the_support(linear: dict) -> None:
    core, truth = linear["core"], linear["truth"]
    assert truth.obj_linear_velocity.shape == (3,) and truth.obj_angular_velocity.shape == (3,)
    assert np.allclose(truth.transform_support_to_base,
                       core.support_motion.transform_support_to_base(core.time), atol=1e-9)
    fields = ground_truth_motion(truth)
    msg = GroundTruth(pose_obj_in_base={"position": [0, 0, 0], "quat_wxyz": [1, 0, 0, 0]},
                      pose_cam_in_base={"position": [0, 0, 0], "quat_wxyz": [1, 0, 0, 0]},
                      **fields)
    assert msg.obj_linear_velocity == pytest.approx(list(truth.obj_linear_velocity))
    assert msg.pose_support_in_base.position == pytest.approx(
        list(truth.transform_support_to_base[:3, 3]))


@pytest.mark.parametrize("motion", ["linear:0.05:30", "still"])
def test_the_node_publishes_the_motion_truth_of_a_moving_task_only(motion: str) -> None:
    net = MemoryNetwork()
    core = _core(motion)
    node = SimNode(net.bus("sim"), core, NodeConfig(lockstep_deadline=1e-4, camera_rate=0.0))
    truths: list[GroundTruth] = []
    net.bus("eval").subscribe(topics.TRUTH, lambda _env, msg: truths.append(msg))
    try:
        node.run(max_steps=25)
    finally:
        node.close()
        core.close()
    assert len(truths) == 3
    for msg in truths:
        fields = (msg.obj_linear_velocity, msg.obj_angular_velocity, msg.pose_support_in_base)
        if motion == "still":
            assert fields == (None, None, None)
        else:
            assert all(f is not None for f in fields)
    if motion != "still":
        assert np.linalg.norm(truths[-1].obj_linear_velocity) == pytest.approx(0.05, abs=5e-3)


def test_the_turntable_carries_the_object_round_within_2_mm_and_half_a_degree() -> None:
    core = _core("turntable:0.10")
    try:
        H_start = core.world.transform_object_to_base()
        _run(core, 1.5)
        position, rotation = _errors(core, H_start)
        assert position < 2e-3 and rotation < math.radians(0.5), (position, rotation)
        assert rotation_angle_between(core.world.transform_object_to_base()[:3, :3],
                                      H_start[:3, :3]) == pytest.approx(1.0, abs=0.01)
        assert core.world.object_on_support()
        truth = core.truth()
        assert truth.obj_angular_velocity[2] == pytest.approx(0.10 / 0.15, rel=0.02)
        assert core.safety.counts["object_knocked"] == 0
    finally:
        core.close()


def test_without_the_twist_the_support_slides_away_and_that_is_a_knock(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The control of the tests above: the pose alone does not carry the object."""
    move = World.move_support

    def pose_only(self: World, H: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
        move(self, H, np.zeros(3), np.zeros(3))

    monkeypatch.setattr(World, "move_support", pose_only)
    core = _core("linear:0.05:30")
    try:
        H_start = core.world.transform_object_to_base()
        _run(core, 0.5)
        position, _ = _errors(core, H_start)
        assert position > 0.02
        assert core.safety.counts["object_knocked"] == 1
    finally:
        core.close()


def test_an_object_pushed_off_the_moving_support_is_knocked() -> None:
    core = _core("linear:0.05:30")
    try:
        _run(core, 0.2)
        assert core.safety.counts["object_knocked"] == 0
        pb.resetBaseVelocity(core.world.object, [0.0, 0.5, 0.0], [0, 0, 0],
                             physicsClientId=core.world.client)
        _run(core, 0.1)
        assert core.safety.counts["object_knocked"] == 1
    finally:
        core.close()


def test_the_monitor_judges_the_object_on_the_support_and_on_the_base_without_one() -> None:
    """Pure: an object carried 0.1 m with its support is not knocked; judged in the base
    frame (a still support) the same motion is."""
    def step(k: int, dx: float, support: bool) -> StepTruth:
        H, Hs = H_MEET.copy(), H_MEET.copy()
        H[0, 3] += dx
        Hs[0, 3] += dx
        Hs[2, 3] -= 0.01
        return StepTruth(t=k * TIME_STEP, q=np.zeros(7), qd=np.zeros(7),
                         finger_motor_speed=0.0, tau_motor=np.zeros(7), object_contacts=(),
                         object_on_support=True, support_links=(), self_collisions=None,
                         transform_object_to_base=H,
                         transform_support_to_base=Hs if support else None)

    for support, knocked in ((True, 0), (False, 1)):
        m = SafetyMonitor()
        Hs0 = H_MEET.copy()
        Hs0[2, 3] -= 0.01
        m.reset(H_MEET, Hs0 if support else None)
        for k in range(100):
            m.step(step(k, 1e-3 * k, support))
        assert m.counts["object_knocked"] == knocked, support


def test_the_still_task_adds_no_pybullet_call(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_args: object) -> None:
        raise AssertionError("a still support is never moved nor read")

    monkeypatch.setattr(World, "move_support", refuse)
    monkeypatch.setattr(World, "support_transform", refuse)
    core = _core("still")
    try:
        assert np.allclose(core.world.transform_object_to_base(), H_MEET, atol=1e-9)
        _run(core, 0.05)
        truth = core.truth()
        assert truth.obj_linear_velocity is None and truth.obj_angular_velocity is None
        assert truth.transform_support_to_base is None and ground_truth_motion(truth) == {}
        assert not core.support_motion.moving
    finally:
        core.close()


def test_a_reset_after_a_moving_episode_puts_the_support_back_at_rest() -> None:
    core = _core("circular:0.10")
    world = core.world
    try:
        _run(core, 0.3)
        lin, ang = pb.getBaseVelocity(world.support, physicsClientId=world.client)
        assert np.linalg.norm(lin) == pytest.approx(0.10, rel=0.05)
        for motion in ("circular:0.10", "still"):
            core.config.motion = motion
            core.reset(start_configuration("a"), H_MEET, seed=SEED)
            lin, ang = pb.getBaseVelocity(world.support, physicsClientId=world.client)
            assert np.allclose(lin, 0.0) and np.allclose(ang, 0.0), motion
            assert core.motion == episode_task(motion, SEED, H_MEET)  # what launch judges
            H_start = core.motion.start_transform(H_MEET)
            assert np.allclose(world.transform_object_to_base(), H_start, atol=1e-9)
            H_support = world.support_transform()
            assert np.allclose(H_support[:3, :3], H_start[:3, :3], atol=1e-9)
            assert np.allclose(H_support[:3, 3], H_start[:3, 3] - 0.01 * H_start[:3, 1],
                               atol=1e-9)
        assert core.motion.kind == "still"
        _run(core, 0.1)
        assert np.allclose(world.support_transform(), H_support, atol=1e-12)
        assert np.allclose(world.transform_object_to_base(), H_MEET, atol=5e-4)
    finally:
        core.close()


def test_the_support_twist_is_the_rate_of_its_pose() -> None:
    """Pure: the analytic twist and the one-step twist agree with finite differences."""
    H_support = H_MEET.copy()
    H_support[:3, 3] += [0.01, -0.02, -0.01]  # off the object: the turn's arm shows
    for spec in ("linear:0.05:30", "turntable:0.10:10", "sinusoid:0.03:200"):
        sm = SupportMotion.at_reset(parse_motion(spec), H_support, H_MEET)
        t, h = 1.3, 1e-6
        fd = (sm.transform_support_to_base(t + h)[:3, 3]
              - sm.transform_support_to_base(t - h)[:3, 3]) / (2 * h)
        linear, angular = sm.twist(t)
        assert np.allclose(linear, fd, atol=1e-7), spec
        step_linear, step_angular = sm.step_twist(t - TIME_STEP / 2)
        assert np.allclose(step_linear, linear, atol=1e-5)
        assert np.allclose(step_angular, angular, atol=1e-9)


def test_a_bad_motion_spec_is_refused_at_start_up(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(MotionError):
        SimConfig(motion="warp:0.1")
    with pytest.raises(SystemExit):
        parser().parse_args(["--run-id", "r", "--motion", "warp:0.1"])
    err = capsys.readouterr().err
    assert "--motion" in err and "MotionError" in err and "unknown motion" in err
    assert parser().parse_args(["--run-id", "r"]).motion == "still"
    assert parser().parse_args(["--run-id", "r", "--motion", "linear:0.05"]).motion \
        == "linear:0.05"
