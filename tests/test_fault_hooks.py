"""Injected faults carried out by the services themselves (``--fault``, common/faults.py):
sim ``drop`` and ``occlude``, vision ``false``; and the estimator's answer to false
detections (its innovation gates). Deterministic: accumulators pick the frames, seeded
generators draw the jumps."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common.bus import Bus, BusConfig, MemoryNetwork
from common.convert import matrix_from_pose, pose_from_matrix
from common.faults import for_service, parse_fault
from models import grasp_object
from models.params import CAMERA, SCENARIO
from models.robot import Robot
from models.rotations import homogeneous, rot_x, rotation_angle_between
from schemas import topics
from schemas.image import CameraImage
from schemas.perception import CameraPoseMeasurement
from services.estimator.ekf import FilterConfig, ObjectPoseFilter, Outcome
from services.sim.core import SimConfig, SimCore
from services.sim.node import NodeConfig, SimNode
from services.sim.render_worker import OCCLUSION_COLOUR
from services.vision.detector import MarkerPoseEstimator, to_gray
from services.vision.node import NodeConfig as VisionConfig
from services.vision.node import VisionNode, false_measurement, intrinsics_of
from tests.processes import render_frame_from_b
from tests.waiting import LOADED_S, wait_until

SCALE = 0.5  # 512^2 images: markers still detected, rendering cheap


def _faults(*specs: str, service: str) -> list:
    return for_service([parse_fault(s) for s in specs], service)


@pytest.fixture(scope="module")
def sim_core():
    """A sim at 512^2 with the object in view from (6.1b) (seed 1, as the vision tests)."""
    core = SimCore(SimConfig(camera_scale=SCALE))
    core.reset(np.asarray(SCENARIO.q0_b), grasp_object.random_object_pose(1))
    yield core
    core.close()


def _sim_images(core: SimCore, faults: list, steps: int) -> tuple[SimNode, list]:
    """Run a fresh node for ``steps`` steps (realtime: no waiting for torques)."""
    core.reset(np.asarray(SCENARIO.q0_b), grasp_object.random_object_pose(1))
    net = MemoryNetwork()
    images: list = []
    net.bus("vision").subscribe(topics.IMAGE, lambda env, img: images.append((env.stamp, img)))
    # frames rendered in the loop: a render worker's frames come when they are ready in
    # realtime, and these tests are about which frames the faults take
    node = SimNode(net.bus("sim"), core, NodeConfig(mode="realtime", camera_rate=20.0,
                                                    render_worker=False), faults=faults)
    try:
        node.run(max_steps=steps)
    finally:
        node.close()
    return node, images


# ---------------------------------------------------------------------- sim: drop
def test_drop_leaves_out_the_given_fraction_of_frames_in_its_window(sim_core) -> None:
    """drop:0.5@0.1-0.3: of the frames at 0.10, 0.15, 0.20, 0.25 s every second goes."""
    node, images = _sim_images(sim_core, _faults("drop:0.5@0.1-0.3", service="sim"), 400)
    stamps = [round(t, 3) for t, _ in images]
    assert stamps == [0.0, 0.05, 0.1, 0.2, 0.3, 0.35]
    assert node.counters["frames_dropped_fault"] == 2
    assert node.counters["images"] == 6


def test_drop_everything_and_reproducible(sim_core) -> None:
    """drop:1@0.1 drops every frame from 0.1 s; the same spec gives the same frames."""
    node, images = _sim_images(sim_core, _faults("drop:1@0.1", service="sim"), 300)
    assert [round(t, 3) for t, _ in images] == [0.0, 0.05]
    assert node.counters["frames_dropped_fault"] == 4
    runs = [[round(t, 3) for t, _ in _sim_images(
        sim_core, _faults("drop:0.3@0-1", service="sim"), 500)[1]] for _ in range(2)]
    assert runs[0] == runs[1] and len(runs[0]) == 10 - 3  # 10 frames, 0.3 * 10 dropped


# ---------------------------------------------------------------------- sim: occlude
def test_occlude_hides_the_markers(sim_core) -> None:
    """occlude@0.05-0.1: that frame has a flat box over the object and no marker in it;
    the frames before and after still give a pose."""
    node, images = _sim_images(sim_core, _faults("occlude@0.05-0.1", service="sim"), 120)
    assert [round(t, 3) for t, _ in images] == [0.0, 0.05, 0.1]
    assert node.counters["frames_occluded_fault"] == 1
    estimator = MarkerPoseEstimator()
    results = []
    for _, img in images:
        results.append(estimator.estimate_gray(to_gray(img.pixels, img.header.encoding),
                                               intrinsics_of(img)))
    assert [r.ok for r in results] == [True, False, True]
    assert results[1].corners_px == {}
    painted = np.all(images[1][1].pixels == OCCLUSION_COLOUR, axis=2)
    assert 0.005 < painted.mean() < 0.9  # a box around the object, not the whole frame
    unpainted = np.all(images[0][1].pixels == OCCLUSION_COLOUR, axis=2)
    assert unpainted.mean() < 0.1 * painted.mean()


# ---------------------------------------------------------------------- vision: false
def test_false_measurement_jumps_5_to_50_cm_seeded() -> None:
    H = homogeneous(rot_x(np.pi - 0.2), [0.01, 0.02, 0.4])
    msg = CameraPoseMeasurement(status="ok", pose_obj_in_cam=pose_from_matrix(H),
                                marker_ids=[1, 2], n_points=8, image_stamp=1.0)
    draws = []
    for seed in (0, 0, 1):
        rng = np.random.default_rng(seed)
        draws.append([matrix_from_pose(false_measurement(msg, rng).pose_obj_in_cam)
                      for _ in range(200)])
    jumps = np.array([np.linalg.norm(F[:3, 3] - H[:3, 3]) for F in draws[0]])
    assert jumps.min() >= 0.05 - 1e-9 and jumps.max() <= 0.50 + 1e-9
    assert jumps.min() < 0.08 and jumps.max() > 0.45  # the whole range is used
    assert all(rotation_angle_between(F[:3, :3], H[:3, :3]) < 1e-6 for F in draws[0])
    assert all(np.array_equal(a, b) for a, b in zip(draws[0], draws[1], strict=True))
    assert not np.array_equal(draws[0][0], draws[2][0])


@pytest.fixture(scope="module")
def rendered():
    """One 512^2 frame of the object from (6.1b) and its truth H_c^o."""
    return render_frame_from_b(SCALE)


def test_vision_node_replaces_every_second_detection_in_the_window(
        free_port: int, namespace: str, rendered) -> None:
    """false:0.5@1-2 over real Zenoh (mocked sim and estimator): of the images at
    1.0, 1.2, ..., 1.8 s the 2nd and 4th are answered with a pose 5-50 cm off, the
    ones outside the window are untouched; counted in the heartbeat."""
    pixels, truth = rendered
    intr = CAMERA.scaled(SCALE)
    vision_bus = Bus(BusConfig.loopback(namespace, "vision", listen_port=free_port))
    peer_bus = Bus(BusConfig.loopback(namespace, "peer", connect_ports=(free_port,)))
    poses: list = []
    beats: list = []
    cond = threading.Condition()

    def on_pose(_env, msg) -> None:
        with cond:
            poses.append(msg)
            cond.notify_all()

    peer_bus.subscribe(topics.CAMERA_POSE, on_pose)
    peer_bus.subscribe(topics.STATUS, lambda _env, st: beats.append(st))
    node = VisionNode(vision_bus, config=VisionConfig(status_period=0.1),
                      faults=_faults("false:0.5@1-2", service="vision"))
    try:
        pub = peer_bus.publisher(topics.IMAGE)
        assert pub.wait_for_subscribers(LOADED_S)
        assert node._pub_pose.wait_for_subscribers(LOADED_S)
        stamps = [0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2]
        for k, t in enumerate(stamps):
            pub.put(CameraImage.from_array(pixels, encoding="bgr8", exposure_stamp=t,
                                           fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy),
                    stamp=t)
            with cond:  # one at a time: the mailbox is latest-wins
                assert cond.wait_for(lambda k=k: len(poses) > k, 10.0)
        # one measurement per image: with all eight answered nothing more can come; then
        # a heartbeat sent after the eighth was counted
        wait_until(lambda: any(b.counters.get("images", 0) >= len(stamps) for b in beats),
                   10.0, "a vision heartbeat counting all images",
                   observe=lambda: [b.counters.get("images") for b in beats[-3:]])
    finally:
        node.close()
        peer_bus.close()
        vision_bus.close()
    assert [m.image_stamp for m in poses] == stamps
    assert all(m.status == "ok" for m in poses)
    errors = [np.linalg.norm(matrix_from_pose(m.pose_obj_in_cam)[:3, 3] - truth[:3, 3])
              for m in poses]
    false = [e > 0.04 for e in errors]
    assert false == [False, False, True, False, True, False, False, False], errors
    assert all(0.045 < e < 0.51 for e, f in zip(errors, false, strict=True) if f)
    assert all(e < 0.005 for e, f in zip(errors, false, strict=True) if not f)
    assert node.counters["false_detections_injected"] == 2
    assert beats[-1].counters["false_detections_injected"] == 2


# ---------------------------------------------------------------------- estimator
SIGMA_POS, SIGMA_ROT = 1e-3, np.deg2rad(0.3)  # [m], [rad] vision-like noise
DT = 1e-3  # [s]


class _Motion:
    """Scripted camera motion q(t) = q0 + A sin(w t), static object 0.4 m ahead."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.q0 = np.asarray(SCENARIO.q0_a)
        self.A = np.deg2rad([5, 4, 5, 6, 5, 8, 10])
        self.w = 2.0 * np.array([1.1, 1.3, 0.9, 1.7, 1.2, 2.0, 1.5])
        self.transform_object_to_base = robot.fk(self.q0, "camera") @ homogeneous(
            rot_x(np.pi - 0.3), [0.02, -0.03, 0.4])

    def joint(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.q0 + self.A * np.sin(self.w * t), self.A * self.w * np.cos(self.w * t)

    def object_to_camera(self, t: float) -> np.ndarray:
        return np.linalg.inv(self.robot.fk(self.joint(t)[0], "camera")) \
            @ self.transform_object_to_base


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def _stream(robot: Robot, config: FilterConfig, false_every: int, jump: float,
            duration: float = 3.0, rate: float = 10.0, seed: int = 0,
            ) -> tuple[ObjectPoseFilter, float, list[Outcome]]:
    """Good measurements at ``rate`` with every ``false_every``-th one after 1 s moved by
    ``jump`` [m] (random direction); returns the filter, the worst estimate error
    after 1 s [m] and the outcomes of the false ones."""
    motion, filt = _Motion(robot), ObjectPoseFilter(config, robot)
    rng = np.random.default_rng(seed)
    every, n, worst, outcomes = int(round(1.0 / (rate * DT))), 0, 0.0, []
    for k in range(int(round(duration / DT)) + 1):
        t = k * DT
        filt.on_joint_state(t, *motion.joint(t))
        if k % every == 0:
            H = motion.object_to_camera(t).copy()
            H[:3, 3] += rng.normal(0.0, SIGMA_POS, 3)
            n += 1
            false = t > 1.0 and n % false_every == 0
            if false:
                d = rng.normal(size=3)
                H[:3, 3] += jump * d / np.linalg.norm(d)
            outcome = filt.on_measurement(t, H)
            if false:
                outcomes.append(outcome)
        if t > 1.0:
            H_est = filt.estimate(t).transform_object_to_base
            worst = max(worst, float(np.linalg.norm(
                H_est[:3, 3] - motion.transform_object_to_base[:3, 3])))
    return filt, worst, outcomes


@pytest.mark.parametrize("jump", [0.05, 0.10, 0.50])
def test_false_detections_do_not_pull_the_estimate(robot: Robot, jump: float) -> None:
    """Table A.5 R and Q (the node default): every second measurement after 1 s is a
    false one 5 / 10 / 50 cm off; all are gated and the estimate stays within 3 mm of
    the truth (with the chi-square gate alone a 5 cm one passed: squared distance ~1.5,
    and pulled the estimate ~4 cm)."""
    filt, worst, outcomes = _stream(robot, FilterConfig(), 2, jump)
    assert outcomes == [Outcome.GATED] * len(outcomes) and len(outcomes) == 10
    assert worst < 3e-3, worst
    assert filt.counters["measurements_gated"] == 10
    assert filt.counters["reinitialisations"] == 0


def test_chi_square_gate_alone_lets_a_5_cm_jump_through(robot: Robot) -> None:
    """Why the distance gate exists: without it a 5 cm jump passes Table A.5's gate."""
    config = FilterConfig(gate_translation=np.inf, gate_rotation=np.inf)
    filt, worst, outcomes = _stream(robot, config, 2, 0.05)
    assert Outcome.ACCEPTED in outcomes
    assert worst > 0.02
    _, worst_50, outcomes_50 = _stream(robot, config, 2, 0.50)
    assert set(outcomes_50) == {Outcome.GATED} and worst_50 < 3e-3


def test_only_false_detections_never_reinitialise(robot: Robot) -> None:
    """Every measurement after 1 s false (p = 1): scattered, so the filter keeps its
    estimate (it ages out instead) rather than re-starting from a false one."""
    filt, worst, outcomes = _stream(robot, FilterConfig(max_age=5.0), 1, 0.2)
    assert set(outcomes) == {Outcome.GATED} and len(outcomes) == 20
    assert filt.counters["reinitialisations"] == 0
    assert worst < 3e-3


def test_a_really_moved_object_reinitialises(robot: Robot) -> None:
    """The object moved 10 cm (consistent measurements): 3 rejections, then a re-start."""
    motion, filt = _Motion(robot), ObjectPoseFilter(FilterConfig(), robot)
    outcomes = []
    for k in range(2001):
        t = k * DT
        filt.on_joint_state(t, *motion.joint(t))
        if k % 100 == 0:
            H = motion.object_to_camera(t).copy()
            if t > 1.0:
                H[:3, 3] += motion.object_to_camera(t)[:3, :3] @ [0.1, 0.0, 0.0]
            outcomes.append(filt.on_measurement(t, H))
    assert outcomes[11:14] == [Outcome.GATED] * 2 + [Outcome.REINITIALISED]
    assert filt.counters["reinitialisations"] == 1
    assert filt.counters["measurements_gated_distance"] == 3  # the 3rd too, then re-start
