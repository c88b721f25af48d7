"""Centres of mass perturbed per episode (realism robot.inertia_mismatch, issue 13, item 2):
the draw (RobotRealism.draw), the URDF with moved COMs (services.sim.robot_assets), the
robot body rebuilt at SimCore.reset (World.set_com_offsets) and what the rebuilt body
must keep: joint state, inertial scales, indices, rendering.

The sim's gravity torque is checked against an independent prediction: gravity is
linear in each body's mass m and first moment m c, so moving body b's COM from c_b to
c_b + d_b (and scaling its mass by s_b) changes g(q) by
g_points(s_b m_b at c_b + d_b) - g_points(m_b at c_b), both computed with pinocchio on
the nominal (controller's) model with point masses added at those levers.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pybullet as pb
import pytest

from models import grasp_object as obj
from models.params import ARM, CAMERA, HAND, HAND_BODY, SCENARIO
from models.realism import EPISODE_SALT, Realism
from models.realism.robot import RobotDraw, flange_com_distance_m
from models.robot import Robot
from models.robot_description import build_description
from services.sim import robot_assets as ra
from services.sim.core import SimConfig, SimCore, com_offsets, inertial_scales
from services.sim.world import INERTIAL_LINKS, World
from services.vision.detector import MarkerPoseEstimator, to_gray

Q0 = np.asarray(SCENARIO.q0_a)
Q1 = Q0 + np.deg2rad([20.0, 15.0, -10.0, 20.0, 15.0, -20.0, 30.0])
POSE = obj.random_object_pose(2)  # (6.3) pose whose three markers are all seen from q0_a
IDEAL = Realism.ideal()
MISMATCH = IDEAL.with_on("robot.inertia_mismatch")
DESC = build_description()
#: explicit offsets [m] per link: 3-8 mm, signs mixed (a sign error shows)
OFFSETS = {n: (0.003 + 0.0005 * k, -0.004 + 0.001 * (k % 3), 0.008 - 0.0007 * k)
           for k, n in enumerate(INERTIAL_LINKS)}


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


# ------------------------------------------------------------------------ the draw
def test_the_draw_is_per_seed_within_its_ranges_and_zero_when_off() -> None:
    """Links: each axis within +-5 mm; hand and camera within +-20 % of their COM's
    distance from the flange; reproducible per seed; zero with the effect off. The COMs
    are drawn after the scales from the same robot stream, so the scales a seed drew
    before the COMs existed are unchanged (the stream is replayed here)."""
    r = MISMATCH.robot
    assert IDEAL.draw_episode(5).robot == RobotDraw()
    assert Realism.default().without("robot.inertia_mismatch").draw_episode(5).robot == \
        RobotDraw()
    d = MISMATCH.draw_episode(5).robot
    assert d == MISMATCH.draw_episode(5).robot != MISMATCH.draw_episode(6).robot
    rng = np.random.default_rng(np.random.SeedSequence([EPISODE_SALT, 5]).spawn(3)[1])
    hand, cam = rng.uniform(0.8, 1.2, size=2)
    links = rng.uniform(0.95, 1.05, size=(2, 7))
    link_com = rng.uniform(-1.0, 1.0, size=(7, 3)) * 0.005
    body_com = rng.uniform(-1.0, 1.0, size=(2, 3)) * 0.2
    assert (d.hand_mass_scale, d.camera_mass_scale) == (hand, cam)
    assert d.link_mass_scales == tuple(links[0]) and d.link_inertia_scales == tuple(links[1])
    np.testing.assert_array_equal(d.link_com_offsets_m, link_com)
    np.testing.assert_allclose(d.hand_com_offset_m, body_com[0] * (ARM.l_h - 0.045),
                               rtol=1e-14)
    np.testing.assert_allclose(d.camera_com_offset_m,
                               body_com[1] * flange_com_distance_m("camera"), rtol=1e-15)
    assert r.link_com_offset_m == 0.005 and r.hand_camera_com_fraction == 0.2
    assert np.all(np.abs(d.link_com_offsets_m) <= 0.005)
    assert len({v for xyz in d.link_com_offsets_m for v in xyz}) == 21  # per link and axis


def test_flange_distances_of_hand_and_camera_coms(robot: Robot) -> None:
    """The COM's distance from frame e, from the pinocchio model's frames (hand: the SDH2
    base's COM 45 mm below frame h, l_h = 104.3 mm beyond the flange)."""
    H_e = robot.fk(Q0, "flange")
    for name in ("hand", "camera"):
        com = robot.fk(Q0, name) @ np.append(DESC.link(name).body.com, 1.0)
        assert flange_com_distance_m(name) == pytest.approx(
            np.linalg.norm(com[:3] - H_e[:3, 3]), abs=1e-12)
    assert flange_com_distance_m("hand") == pytest.approx(ARM.l_h + HAND_BODY.com[2])
    with pytest.raises(ValueError):
        flange_com_distance_m("iiwa_link_3")


# ------------------------------------------------------------------- the assets
def test_the_urdf_moves_only_the_coms(tmp_path) -> None:
    """Zero offsets: the nominal URDF the controller loads. Others: a file per content in
    which only the <inertial><origin> of the perturbed links differ, by their offsets."""
    from models.urdf import urdf_path

    assert ra.com_urdf_path(None) == ra.com_urdf_path({}) == urdf_path()
    assert ra.com_urdf_path({"hand": (0.0, 0.0, 0.0)}) == urdf_path()
    path = ra.com_urdf_path(OFFSETS, tmp_path)
    assert path.parent == tmp_path and path == ra.com_urdf_path(OFFSETS, tmp_path)
    assert ra.com_urdf_path({"hand": (0.001, 0.0, 0.0)}, tmp_path) != path
    nominal, moved = urdf_path().read_text().splitlines(), path.read_text().splitlines()
    assert len(nominal) == len(moved)
    changed = [(a, b) for a, b in zip(nominal, moved, strict=True) if a != b]
    assert len(changed) == len(INERTIAL_LINKS)  # one <inertial><origin> per link
    for a, b in changed:
        assert a.strip().startswith("<origin xyz=") and b.strip().startswith("<origin xyz=")
    for name, d in OFFSETS.items():
        link = ra.com_description(ra.com_offsets_key(OFFSETS)).link(name)
        np.testing.assert_allclose(link.body.com, np.add(DESC.link(name).body.com, d),
                                   atol=1e-17)
        assert link.body.mass == DESC.link(name).body.mass
    with pytest.raises(ValueError):
        ra.com_offsets_key({"iiwa_link_0": (0.0, 0.0, 0.0)})
    with pytest.raises(ValueError):
        ra.com_offsets_key({"hand": (0.0, np.nan, 0.0)})


# --------------------------------------------------------------------- the sim
def _local_coms(world: World) -> dict[str, np.ndarray]:
    c = world.client
    return {n: np.asarray(pb.getDynamicsInfo(world.robot, world.link_index[n],
                                             physicsClientId=c)[3]) for n in INERTIAL_LINKS}


def _expected_gravity_change(robot: Robot, q: np.ndarray, offsets, scales) -> np.ndarray:
    """g_sim(q) - g_nominal(q) [N m] that moving each body's COM by ``offsets`` [m] and
    scaling its mass by ``scales`` predicts (module docstring), fingers at q_h,0."""
    moved, nominal = robot.model.copy(), robot.model.copy()
    for name in INERTIAL_LINKS:
        body = DESC.link(name).body
        if name.startswith("iiwa_link_"):
            joint, placement = int(name[-1]), pin.SE3.Identity()
        else:  # hand and camera are merged into joint 7 at their frame's placement
            frame = robot.model.frames[robot.model.getFrameId(name)]
            joint, placement = frame.parentJoint, frame.placement
        c = np.asarray(body.com, dtype=float)
        for model, mass, lever in ((moved, body.mass * scales[name][0], c + offsets[name]),
                                   (nominal, body.mass, c)):
            model.inertias[joint] = model.inertias[joint] + placement.act(
                pin.Inertia(mass, lever, np.zeros((3, 3))))
    return (pin.computeGeneralizedGravity(moved, moved.createData(), q)
            - pin.computeGeneralizedGravity(nominal, nominal.createData(), q))


def test_offsets_reach_pybullet_and_move_the_gravity_torque(robot: Robot) -> None:
    """Explicit offsets: the rebuilt body's local inertial positions are nominal + offset,
    its gravity torque differs from the nominal model's by the prediction (~1e-15 N m
    measured; the change itself is up to 0.9 N m), and back to zero offsets the nominal
    body returns exactly."""
    world = World(renderer="tiny")
    try:
        world.reset(Q0, np.asarray(HAND.q_h0), POSE)
        nominal_coms = _local_coms(world)
        for name in INERTIAL_LINKS:
            np.testing.assert_array_equal(nominal_coms[name], DESC.link(name).body.com)
        g_nominal = {tuple(q): world.gravity_torque(q) for q in (Q0, Q1)}
        world.set_com_offsets(OFFSETS)
        world.reset(Q0, np.asarray(HAND.q_h0), POSE)
        assert world.robot_rebuilds == 1
        for name, com in _local_coms(world).items():
            np.testing.assert_allclose(com, nominal_coms[name] + OFFSETS[name], rtol=0,
                                       atol=1e-15)
        ones = {n: (1.0, 1.0) for n in INERTIAL_LINKS}
        for q in (Q0, Q1):
            np.testing.assert_allclose(g_nominal[tuple(q)], robot.gravity(q), atol=1e-9)
            want = _expected_gravity_change(robot, q, OFFSETS, ones)
            got = world.gravity_torque(q) - robot.gravity(q)
            assert np.abs(want).max() > 0.1  # a change the tolerance cannot hide
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        world.set_com_offsets(None)
        assert world.robot_rebuilds == 2
        for name, com in _local_coms(world).items():
            np.testing.assert_array_equal(com, nominal_coms[name])
        np.testing.assert_array_equal(world.gravity_torque(Q0), g_nominal[tuple(Q0)])
    finally:
        world.close()


def test_each_reset_applies_its_seeds_coms_with_the_mass_scales(robot: Robot) -> None:
    """SimCore with inertia_mismatch: each seed's reset rebuilds the robot with that
    draw's COMs (a second seed: new offsets, no stale body; the same draw again: no
    rebuild), keeps the mass scales, and its gravity torque is the prediction for COMs
    and masses together. The arm starts at q0 at rest, everything the world keeps about
    the robot is that of a fresh world."""
    reference = World(renderer="tiny")
    sim = SimCore(SimConfig(realism=MISMATCH, renderer="tiny"))
    try:
        reference.reset(Q0, np.asarray(HAND.q_h0), POSE)
        w = sim.world
        rebuilds = w.robot_rebuilds
        assert rebuilds == 1  # the constructor's reset for seed 0
        seen = []
        for seed in (3, 4):
            sim.reset(Q0, POSE, seed=seed)
            draw = sim.episode_draw
            assert draw == MISMATCH.draw_episode(seed)
            assert w.robot_rebuilds == rebuilds + len(seen) + 1
            offsets, scales = com_offsets(draw), inertial_scales(draw)
            coms = _local_coms(w)
            for name in INERTIAL_LINKS:
                assert np.any(offsets[name])
                np.testing.assert_allclose(coms[name], np.add(DESC.link(name).body.com,
                                                              offsets[name]), atol=1e-15)
                info = pb.getDynamicsInfo(w.robot, w.link_index[name], physicsClientId=w.client)
                assert info[0] == pytest.approx(reference.nominal_inertials[name][0]
                                                * scales[name][0], rel=1e-12)
            got = w.gravity_torque(Q0) - robot.gravity(Q0)
            np.testing.assert_allclose(got, _expected_gravity_change(robot, Q0, offsets,
                                                                     scales), atol=1e-9)
            q, qd = w.arm_state()
            np.testing.assert_allclose(q, Q0, atol=1e-12)
            np.testing.assert_array_equal(qd, np.zeros(7))
            np.testing.assert_allclose(w.finger_state()[0], HAND.q_h0, atol=1e-12)
            _assert_same_bookkeeping(reference, w)
            seen.append(coms)
        assert not np.allclose(seen[0]["hand"], seen[1]["hand"])
        sim.reset(Q0, POSE, seed=4)
        assert w.robot_rebuilds == rebuilds + 2
    finally:
        sim.close()
        reference.close()


def _assert_same_bookkeeping(a: World, b: World) -> None:
    """Indices, names, self-collision pairs, the camera pose and the arm's joint modes of
    two worlds' robots agree (the rebuilt one is like a fresh one)."""
    for attr in ("link_index", "arm_joints", "finger_joints", "finger_read", "camera_link",
                 "_link_names", "_self_collision_pairs", "_movable", "nominal_inertials"):
        assert getattr(a, attr) == getattr(b, attr), attr
    # PyBullet derives a link's frame from its COM frame in single precision (1.2e-7 m
    # measured, the nominal body's frames carry the same rounding of its nominal COMs)
    np.testing.assert_allclose(b.transform_camera_to_base(), a.transform_camera_to_base(),
                               atol=1e-6)
    assert b.self_collisions() == a.self_collisions() == ()
    assert b.support_contact_links() == a.support_contact_links()


def test_a_rebuild_keeps_the_joint_state_scales_and_commands() -> None:
    """Mid-motion, a rebuild keeps every joint's position and velocity, the inertial
    scales, and the finger command (the same next step on either body)."""
    world = World(renderer="tiny")
    try:
        world.reset(Q0, np.asarray(HAND.q_h0), POSE)
        scales = {"hand": (1.1, 1.1), "iiwa_link_4": (0.97, 1.02)}
        world.set_inertial_scales(scales)
        c = world.client
        for k, j in enumerate(world._movable):
            pb.resetJointState(world.robot, j, float(Q1[k % 7]) * 0.5, 0.01 * (k + 1),
                               physicsClientId=c)
        world.set_finger_velocity(np.full(7, 0.1))
        before = pb.getJointStates(world.robot, world._movable, physicsClientId=c)
        masses = {n: pb.getDynamicsInfo(world.robot, world.link_index[n],
                                        physicsClientId=c)[:3] for n in INERTIAL_LINKS}
        world.set_com_offsets(OFFSETS)
        after = pb.getJointStates(world.robot, world._movable, physicsClientId=c)
        assert [s[:2] for s in after] == [s[:2] for s in before]
        for name in INERTIAL_LINKS:
            info = pb.getDynamicsInfo(world.robot, world.link_index[name], physicsClientId=c)
            assert info[0] == masses[name][0] and info[2] == masses[name][2], name
        assert world.inertial_scales["hand"] == (1.1, 1.1)
        np.testing.assert_array_equal(world._finger_command, np.full(7, 0.1))
        world.set_com_offsets(OFFSETS)  # the same offsets again: nothing to do
        assert world.robot_rebuilds == 1
    finally:
        world.close()


@pytest.mark.parametrize("realism", [IDEAL, Realism.default().without("robot.inertia_mismatch")],
                         ids=["ideal", "default-without-inertia-mismatch"])
def test_zero_offsets_never_rebuild(monkeypatch, realism: Realism) -> None:
    """The ideal profile (or any with inertia_mismatch off) touches nothing: no URDF
    written, no robot body removed or loaded, the body id and its nominal inertial frames
    stay (the world runs as before the COMs existed)."""
    sim = SimCore(SimConfig(realism=realism, renderer="tiny"))
    try:
        w = sim.world
        body = w.robot
        remove = pb.removeBody

        def no_robot_removal(unique_id: int, **kwargs) -> None:
            assert unique_id != body, "the robot body must not be rebuilt"
            remove(unique_id, **kwargs)

        def forbidden(*args, **kwargs):
            raise AssertionError("no robot URDF may be loaded or written")

        monkeypatch.setattr(pb, "removeBody", no_robot_removal)
        monkeypatch.setattr(pb, "loadURDF", forbidden)
        monkeypatch.setattr(ra, "urdf_path", forbidden)
        for seed in (1, 2):
            sim.reset(Q0, POSE, seed=seed)
            assert sim.episode_draw.robot.link_com_offsets_m == RobotDraw().link_com_offsets_m
        assert w.robot_rebuilds == 0 and w.robot == body
        for name, com in _local_coms(w).items():
            np.testing.assert_array_equal(com, DESC.link(name).body.com)
    finally:
        sim.close()


def _detected_centres(image: np.ndarray) -> dict[int, np.ndarray]:
    found = MarkerPoseEstimator().detect(to_gray(image))
    return {mid: corners.mean(axis=0) for mid, corners in found.items()}


def test_rendering_after_a_rebuild_sees_the_object() -> None:
    """The sim's EGL renderer follows the rebuilt robot: after each rebuild the camera
    sees every marker where it saw it on the nominal body (the camera frame moves by
    < 1e-6 m through PyBullet's single-precision COM-to-link frames: a few pixels differ
    by a level or two), and back on the nominal body the image is the nominal one, bit for bit."""
    world = World()  # the sim's default EGL renderer
    try:
        world.reset(Q0, np.asarray(HAND.q_h0), POSE)
        nominal = world.render(CAMERA)
        centres = _detected_centres(nominal)
        assert sorted(centres) == sorted(obj.MARKER_CENTRES)
        for scale in (1.0, -1.0):
            world.set_com_offsets({n: scale * np.asarray(d) for n, d in OFFSETS.items()})
            world.reset(Q0, np.asarray(HAND.q_h0), POSE)
            image = world.render(CAMERA)
            found = _detected_centres(image)
            assert sorted(found) == sorted(centres)
            for mid, uv in centres.items():
                assert np.linalg.norm(found[mid] - uv) < 0.05, mid
            assert np.count_nonzero(np.any(image != nominal, axis=2)) < 100
            assert np.abs(image.astype(int) - nominal).max() <= 2
        assert world.robot_rebuilds == 2
        world.set_com_offsets(None)
        world.reset(Q0, np.asarray(HAND.q_h0), POSE)
        assert np.array_equal(world.render(CAMERA), nominal)
    finally:
        world.close()
