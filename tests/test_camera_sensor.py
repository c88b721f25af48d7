"""The camera sensor model (services.sim.camera_sensor), the delivery latency of the sim
node and the vision service's calibration (issue 13, item 1)."""

from __future__ import annotations

import math
import threading

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.camera_realism import errors, views
from common.bus import MemoryNetwork
from models.params import CAMERA, TIME_STEP
from models.realism import Realism
from models.realism.camera import CameraCalibration
from models.robot import Robot
from schemas import topics
from schemas.image import CameraImage
from schemas.robot import JointTorqueCommand
from services.sim.camera import Renderer
from services.sim.camera_sensor import (
    CameraMotion,
    CameraSensor,
    Distortion,
    bayer_mosaic,
    blur_kernel,
    camera_twist,
    demosaic,
    expose,
    frame_rng,
    image_motion_px,
    motion_blur,
)
from services.sim.core import SimConfig, SimCore
from services.sim.node import NodeConfig, SimNode
from services.sim.render_worker import FrameRenderer, RenderJob
from services.sim.world import World
from services.vision.detector import MarkerPoseEstimator
from services.vision.node import intrinsics_of, measure

K512 = CAMERA.scaled(0.5)
COEFFS = Realism().camera.distortion_coeffs


def _blob_image(points_px: np.ndarray, K, sigma: float = 1.2) -> np.ndarray:
    """Gray uint8 image (as BGR) with a Gaussian blob at each pinhole pixel."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(float)
    img = np.zeros((K.height, K.width))
    for x, y in points_px:
        img += np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * sigma**2))
    g = np.clip(img * 250, 0, 255).astype(np.uint8)
    return np.repeat(g[:, :, None], 3, axis=2)


def _centroid(gray: np.ndarray, near: np.ndarray, r: int = 6) -> np.ndarray:
    x0, y0 = (int(round(c)) for c in near)
    patch = gray[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1].astype(float)
    v, u = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
    return np.array([(patch * u).sum(), (patch * v).sum()]) / patch.sum()


# ------------------------------------------------------------------ distortion
def test_distortion_moves_points_where_project_points_puts_them() -> None:
    """A blob at pinhole pixel p lands where cv2.projectPoints with the same coefficients
    puts the point (within 0.5 px), also near the corners where the shift is largest."""
    K = K512
    rng = np.random.default_rng(3)
    pts_c = np.column_stack([rng.uniform(-0.4, 0.4, 12), rng.uniform(-0.4, 0.4, 12),
                             np.ones(12)])
    pts_c[:2] = [[0.42, 0.42, 1.0], [-0.43, 0.41, 1.0]]  # near two corners
    pinhole, _ = cv2.projectPoints(pts_c, np.zeros(3), np.zeros(3), K.matrix(), None)
    truth, _ = cv2.projectPoints(pts_c, np.zeros(3), np.zeros(3), K.matrix(),
                                 np.asarray(COEFFS))
    pinhole, truth = pinhole.reshape(-1, 2), truth.reshape(-1, 2)
    assert np.max(np.linalg.norm(truth - pinhole, axis=1)) > 1.0  # the effect is real
    out = Distortion(K, COEFFS).apply(_blob_image(pinhole, K))[:, :, 0]
    found = np.array([_centroid(out, t) for t in truth])
    assert np.max(np.linalg.norm(found - truth, axis=1)) < 0.5


def test_zero_coefficients_are_the_identity() -> None:
    img = np.random.default_rng(0).integers(0, 256, (64, 80, 3), dtype=np.uint8)
    K = CAMERA.scaled(80 / 1024)
    d = Distortion(K, (0.0,) * 5)
    assert d.identity and d.apply(img) is img
    ideal = Realism.ideal().camera
    assert not ideal.sensor_on
    assert CameraSensor(ideal).apply(img, K, lighting_gain=1.3, rng=frame_rng(0, 0)) is img


# ------------------------------------------------------------------------ blur
def _along(kernel: np.ndarray, du: float, dv: float) -> tuple[float, float]:
    """(centre offset [px], equivalent uniform length sqrt(12 var) [px]) along (du, dv)."""
    h = kernel.shape[0] // 2
    y, x = np.mgrid[-h:h + 1, -h:h + 1]
    d = np.array([du, dv]) / math.hypot(du, dv)
    s = x * d[0] + y * d[1]
    mean = float((kernel * s).sum())
    return mean, math.sqrt(12 * float((kernel * (s - mean) ** 2).sum()))


@pytest.mark.parametrize("du,dv", [(8.0, 0.0), (6.0, -4.5), (0.0, 15.0), (2.5, 1.0)])
def test_blur_kernel_length_is_the_image_motion(du, dv) -> None:
    k = blur_kernel(du, dv)
    assert k is not None and abs(k.sum() - 1) < 1e-5
    mean, length = _along(k, du, dv)
    assert abs(mean) < 0.05  # centred: the render is mid-exposure
    # the bilinear splat adds < 1/6 px^2 to the variance
    assert abs(length - math.hypot(du, dv)) < 0.5


def test_image_motion_matches_the_projection_of_moved_camera() -> None:
    """image_motion_px(camera_twist(...)) equals the pixel displacement of a static point
    between two camera poses (1 ms apart, extrapolated to the exposure)."""
    K = K512
    H_a = np.eye(4)
    H_a[:3, 3] = [0.5, 0.1, 0.9]
    H_a[:3, :3] = Rotation.from_euler("xyz", [170, 10, 30], degrees=True).as_matrix()
    dt, T = TIME_STEP, 0.004
    v_true, w_true = np.array([0.3, -0.2, 0.1]), np.array([0.4, 0.6, -0.8])  # camera frame
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(w_true * dt).as_matrix()
    D[:3, 3] = v_true * dt
    H_b = H_a @ D
    v, w = camera_twist(H_a, H_b, dt)
    assert np.allclose(v, v_true, atol=1e-3) and np.allclose(w, w_true, atol=1e-9)
    for u, vv, depth in ((256, 256, 0.5), (60, 400, 0.3), (450, 40, 0.8)):
        p_c = depth * np.array([(u - K.cx) / K.fx, (vv - K.cy) / K.fy, 1.0])
        p_b = H_a[:3, :3] @ p_c + H_a[:3, 3]  # the static point in the base frame
        D_T = np.eye(4)
        D_T[:3, :3] = Rotation.from_rotvec(w_true * T).as_matrix()
        D_T[:3, 3] = v_true * T
        H_T = np.linalg.inv(H_a @ D_T)
        q = H_T[:3, :3] @ p_b + H_T[:3, 3]
        moved = np.array([K.fx * q[0] / q[2] + K.cx, K.fy * q[1] / q[2] + K.cy])
        du, dv = image_motion_px(v, w, depth, K, u, vv, T)
        assert np.linalg.norm(moved - [u + du, vv + dv]) < 0.02 * math.hypot(du, dv) + 0.01


def test_motion_blur_spreads_a_point_by_the_motion_and_no_motion_is_no_blur() -> None:
    K = K512
    img = np.zeros((K.height, K.width, 3), dtype=np.uint8)
    img[192, 192] = 255  # at the centre of tile (1, 1) of 4 x 4 (tiles of 128 px)
    v, w, depth, T = np.array([-0.6, 0.3, 0.0]), np.zeros(3), 0.4, 0.004
    du, dv = image_motion_px(v, w, depth, K, 191.5, 191.5, T)
    out = motion_blur(img, v, w, depth, K, T, tiles=4)[:, :, 0].astype(float)
    patch = out[160:225, 160:225]
    assert patch.sum() > 0
    kernel = patch / patch.sum()
    pad = np.zeros((65, 65))
    pad[:, :] = kernel
    _, length = _along(pad, du, dv)
    assert abs(length - math.hypot(du, dv)) < 0.6
    assert motion_blur(img, np.zeros(3), np.zeros(3), depth, K, T) is img


# ------------------------------------------------------------- light and noise
FW, READ = 20000.0, 12.0


@pytest.mark.parametrize("value,gain", [(128, 1.0), (40, 1.0), (200, 0.8), (100, 1.2)])
def test_noise_statistics_of_a_flat_patch(value, gain) -> None:
    """Mean g p and variance of the model (shot + read in e-, 8-bit quantisation)."""
    flat = np.full((256, 256, 3), value, dtype=np.uint8)
    out = expose(flat, gain, frame_rng(5, 7), FW, READ).astype(float)
    scale = FW / 255
    mu = value * gain * scale
    var = (mu + READ**2) / scale**2 + 1 / 12
    assert abs(out.mean() - value * gain) < 0.03
    assert abs(out.var() / var - 1) < 0.05


def test_noise_is_deterministic_per_seed_and_frame() -> None:
    flat = np.full((64, 64, 3), 90, dtype=np.uint8)
    a = expose(flat, 1.0, frame_rng(3, 100), FW, READ)
    assert np.array_equal(a, expose(flat, 1.0, frame_rng(3, 100), FW, READ))
    assert not np.array_equal(a, expose(flat, 1.0, frame_rng(3, 150), FW, READ))
    assert not np.array_equal(a, expose(flat, 1.0, frame_rng(4, 100), FW, READ))


def test_mosaic_keeps_one_channel_per_photosite_and_demosaic_restores_flat_colour() -> None:
    """R G / G B from the top-left pixel; a flat colour comes back exactly."""
    rng = np.random.default_rng(4)
    img = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    raw = bayer_mosaic(img)
    assert raw.shape == (6, 8)
    assert np.array_equal(raw[0::2, 0::2], img[0::2, 0::2, 2])  # red
    assert np.array_equal(raw[0::2, 1::2], img[0::2, 1::2, 1])  # green
    assert np.array_equal(raw[1::2, 0::2], img[1::2, 0::2, 1])  # green
    assert np.array_equal(raw[1::2, 1::2], img[1::2, 1::2, 0])  # blue
    flat = np.empty((16, 16, 3), dtype=np.uint8)
    flat[...] = (30, 120, 220)  # B G R
    assert np.array_equal(demosaic(bayer_mosaic(flat))[2:-2, 2:-2], flat[2:-2, 2:-2])
    # each photosite's own value survives the demosaicing
    out = demosaic(raw)
    assert np.array_equal(out[2:-2:2, 2:-2:2, 2], raw[2:-2:2, 2:-2:2])


def test_colour_noise_is_drawn_per_photosite() -> None:
    """Through the sensor, a photosite's own channel has the model's variance; a channel
    interpolated from 4 neighbours a quarter of it, from 2 neighbours a half."""
    cam = Realism.ideal().with_on("camera.noise").camera
    flat = np.full((256, 256, 3), 128, dtype=np.uint8)
    out = CameraSensor(cam).apply(flat, CAMERA.scaled(0.25), rng=frame_rng(5, 7))
    inner = out.astype(float)[2:-2, 2:-2]  # starts on a red photosite
    scale = cam.full_well_e / 255
    var = (128 * scale + cam.read_noise_e**2) / scale**2 + 1 / 12
    assert abs(inner[0::2, 0::2, 2].mean() - 128) < 0.05  # photosites: unbiased
    assert abs(inner.mean() - 128) < 0.3  # OpenCV's integer interpolation rounds half up
    assert abs(inner[0::2, 0::2, 2].var() / var - 1) < 0.06  # red at red
    assert abs(inner[1::2, 1::2, 0].var() / var - 1) < 0.06  # blue at blue
    assert 0.2 < inner[0::2, 0::2, 1].var() / var < 0.33  # green at red: mean of 4
    assert 0.45 < inner[0::2, 1::2, 2].var() / var < 0.6  # red at green: mean of 2
    assert not np.array_equal(out, CameraSensor(cam).apply(flat, CAMERA.scaled(0.25),
                                                          rng=frame_rng(5, 8)))


def test_lighting_gain_scales_the_mean_and_saturates() -> None:
    img = np.random.default_rng(1).integers(20, 200, (128, 128, 3), dtype=np.uint8)
    cam = Realism.ideal().with_on("camera.lighting").camera
    out = CameraSensor(cam).apply(img, CAMERA.scaled(0.125), lighting_gain=0.8)
    assert abs(out.astype(float).mean() / img.astype(float).mean() - 0.8) < 0.005
    bright = CameraSensor(cam).apply(np.full((8, 8, 3), 250, np.uint8), CAMERA.scaled(8 / 1024),
                                     lighting_gain=1.2)
    assert np.all(bright == 255)


# --------------------------------------------------------------------- latency
class _Controller:
    """Answers every joint state with the gravity torque; notes when images arrive."""

    def __init__(self, bus, core: SimCore) -> None:
        self.robot, self.core = Robot(), core
        self.pub = bus.publisher(topics.TORQUE)
        self.images: list[tuple[float, CameraImage]] = []  # (sim time received, image)
        self.lock = threading.Lock()
        bus.subscribe(topics.JOINT_STATE, self._on_state)
        bus.subscribe(topics.IMAGE, self._on_image)

    def _on_state(self, env, msg) -> None:
        step = int(round(env.stamp / TIME_STEP))
        self.pub.put(JointTorqueCommand(tau=self.robot.gravity(np.asarray(msg.q)), step=step),
                     stamp=env.stamp)

    def _on_image(self, env, img) -> None:
        with self.lock:
            self.images.append((self.core.time, img))


def _received(realism: Realism, steps: int) -> list[tuple[float, CameraImage]]:
    net = MemoryNetwork()
    core = SimCore(SimConfig(camera_scale=0.125, realism=realism))
    node = SimNode(net.bus("sim"), core, NodeConfig(lockstep_deadline=0.02, camera_rate=20.0))
    ctl = _Controller(net.bus("controller"), core)
    try:
        node.run(max_steps=steps)
    finally:
        node.close()
        core.close()
    return ctl.images


def test_a_frame_exposed_at_t_is_published_no_earlier_than_t_plus_latency() -> None:
    realism = Realism.ideal().with_on("camera.latency")
    cam = realism.camera
    delay = cam.exposure_time / 2 + cam.delivery_latency
    got = _received(realism, 130)
    stamps = [img.header.exposure_stamp for _, img in got]
    assert stamps == pytest.approx([0.0, 0.05, 0.10])  # the 0.15 frame is not out yet
    for t_rx, img in got:
        lag = t_rx - img.header.exposure_stamp
        assert delay - 1e-9 <= lag < delay + TIME_STEP
    ideal = _received(Realism.ideal(), 60)
    assert [t for t, _ in ideal] == pytest.approx([0.0, 0.05])  # off: at the exposure


def test_sensor_in_the_node_is_deterministic() -> None:
    realism = Realism.default().without("camera.latency")
    a = _received(realism, 101)
    b = _received(realism, 101)
    assert len(a) == 3
    for (_, x), (_, y) in zip(a, b, strict=True):
        assert np.array_equal(x.pixels, y.pixels)


# ----------------------------------------------------------------- calibration
def test_calibration_draw() -> None:
    cam = Realism.default().camera
    a, b = cam.calibration_result(1), cam.calibration_result(2)
    assert a == cam.calibration_result(1) and a != b
    for c in (a, b):
        assert abs(c.fx_factor - 1) < 4 * cam.calib_focal_rel_std
        assert abs(c.cx_offset_px) < 4 * cam.calib_principal_std_px
        assert c.distortion_coeffs != cam.distortion_coeffs
        assert np.allclose(c.distortion_coeffs, cam.distortion_coeffs, rtol=0.15, atol=0)
    exact = Realism.default().without("camera.calibration").camera.calibration_result(1)
    assert exact == CameraCalibration(distortion_coeffs=cam.distortion_coeffs)
    assert Realism.ideal().camera.calibration_result(5).exact


def test_calibrated_intrinsics_follow_the_image_size() -> None:
    c = CameraCalibration(fx_factor=1.002, fy_factor=0.999, cx_offset_px=1.0, cy_offset_px=-2.0)
    K = CAMERA.scaled(0.5)
    img = CameraImage.from_array(np.zeros((K.height, K.width, 3), np.uint8), encoding="bgr8",
                                 exposure_stamp=0.0, fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy)
    Kc = intrinsics_of(img, c)
    assert Kc.fx == pytest.approx(K.fx * 1.002) and Kc.cx == pytest.approx(K.cx + 0.5)
    assert Kc.cy == pytest.approx(K.cy - 1.0)
    assert intrinsics_of(img) == intrinsics_of(img, None)


@pytest.fixture(scope="module")
def distorted_views():
    """Pinhole renders at 1024^2, 0.4 and 0.7 m, markers 470 px off-centre (TinyRenderer)."""
    world = World(renderer="tiny")
    renderer = Renderer(world.client, "tiny")
    try:
        return [v for d in (0.4, 0.7) for v in views(world, renderer, d, 3, 11, 470.0)]
    finally:
        renderer.close()
        world.close()


def test_undistorting_with_the_true_coefficients_beats_ignoring_them(distorted_views) -> None:
    """Distortion only, exact calibration: as good as the pinhole render; with the
    distortion ignored every view is worse, by > 0.5 mm on average."""
    est = MarkerPoseEstimator()
    realism = Realism.ideal().with_on("camera.distortion")
    rows = [errors(img, truth, realism, i, 3, est) for i, (img, truth) in
            enumerate(distorted_views)]
    ideal, cal, raw = (np.array([r[k] for r in rows]) for k in ("ideal", "realism",
                                                                 "no_undistort"))
    assert np.all(np.isfinite(cal)) and np.all(np.isfinite(raw))
    assert np.all(cal <= ideal + 0.5)  # [mm]
    assert np.all(raw > cal)
    assert np.mean(raw - cal) > 0.5  # [mm]


def test_vision_with_calibration_recovers_the_pose_of_realistic_images(distorted_views) -> None:
    """Distortion, noise, lighting and the calibration error of seed 3: a few mm."""
    est = MarkerPoseEstimator()
    rows = [errors(img, truth, Realism.default(), i, 3, est) for i, (img, truth) in
            enumerate(distorted_views)]
    ideal, cal = (np.array([r[k] for r in rows]) for k in ("ideal", "realism"))
    assert np.all(np.isfinite(cal))
    assert np.max(cal) < 5.0 and np.median(cal) < 2.5  # [mm]
    assert np.all(cal <= ideal + 2.5)


def test_vision_node_measure_uses_the_calibration(distorted_views) -> None:
    """measure() with a calibration = the estimator with its intrinsics and distortion;
    the result's corners are the detected (distorted) ones."""
    img, _ = distorted_views[0]
    cam = Realism.ideal().with_on("camera.distortion").camera
    sensed = CameraSensor(cam).apply(img, CAMERA)
    msg_img = CameraImage.from_array(sensed, encoding="bgr8", exposure_stamp=1.0, fx=CAMERA.fx,
                                     fy=CAMERA.fy, cx=CAMERA.cx, cy=CAMERA.cy)
    cal = Realism.default().camera.calibration_result(4)
    msg, result = measure(MarkerPoseEstimator(), msg_img, calibration=cal)
    est = MarkerPoseEstimator()
    direct = est.estimate(sensed, intrinsics_of(msg_img, cal), cal.distortion_coeffs)
    assert msg.status == "ok" and direct.ok
    assert np.allclose(result.transform_object_to_camera, direct.transform_object_to_camera)
    plain = est.estimate(sensed, CAMERA)
    assert not np.allclose(result.transform_object_to_camera, plain.transform_object_to_camera)
    detected = est.detect(cv2.cvtColor(sensed, cv2.COLOR_BGR2GRAY))
    for m in result.marker_ids:
        assert np.allclose(result.corners_px[m], detected[m])


def test_sensor_blurs_only_with_motion() -> None:
    cam = Realism.ideal().with_on("camera.blur").camera
    K = CAMERA.scaled(0.125)
    img = np.zeros((K.height, K.width, 3), np.uint8)
    img[:, 60:68] = 255
    still = CameraSensor(cam).apply(img, K, motion=None)
    assert still is img
    moving = CameraMotion(v=np.array([1.0, 0.0, 0.0]), omega=np.zeros(3), depth=0.3)
    out = CameraSensor(cam).apply(img, K, motion=moving)
    assert not np.array_equal(out, img)
    assert abs(int(out.astype(int).sum()) - int(img.astype(int).sum())) < 0.01 * img.sum()


@pytest.mark.parametrize("profile,seed", [("default", 2), ("ideal", 2), ("no_calibration", 0)])
def test_vision_service_builds_its_calibration_from_the_profile(profile, seed) -> None:
    """``--realism`` + ``--calibration-seed``: the calibration of the profile's camera;
    the ideal camera gives None (the header's pinhole, today's path)."""
    import argparse

    from common.node.lifecycle import ServiceContext
    from common.recording import Recorder
    from services.vision.__main__ import build

    realism = {"default": Realism.default(), "ideal": Realism.ideal(),
               "no_calibration": Realism.default().without("camera.calibration")}[profile]
    args = argparse.Namespace(max_rms=1.5, status_period=1.0, fault_seed=0, record_every=1,
                              realism=realism, calibration_seed=seed)
    ctx = ServiceContext("vision", args, MemoryNetwork().bus("vision"),
                         Recorder("vision", None, ""), [])
    node = build(ctx)
    try:
        got = node.config.calibration
        if profile == "ideal":
            assert got is None
        else:
            assert got == realism.camera.calibration_result(seed)
        if profile == "no_calibration":
            assert got.fx_factor == 1.0
            assert got.distortion_coeffs == realism.camera.distortion_coeffs
    finally:
        node.close()


def test_node_blurs_with_the_camera_twist_of_the_last_step() -> None:
    """The node's sensor step uses the camera poses at steps k-1 and k and the object's
    depth: a camera 1 mm to the side one step earlier (1 m/s) blurs as motion_blur says."""
    net = MemoryNetwork()
    realism = Realism.ideal().with_on("camera.blur")
    core = SimCore(SimConfig(camera_scale=0.25, realism=realism))
    node = SimNode(net.bus("sim"), core, NodeConfig(camera_rate=20.0))
    try:
        K = core.config.intrinsics()
        H_now = core.world.transform_camera_to_base()
        H_prev = H_now.copy()
        H_prev[:3, 3] -= 0.001 * H_now[:3, 0]  # 1 mm along -x_c one step earlier
        render = core.render()
        k = core.step_index
        assert node._motion(k, H_now) is None  # no earlier pose: no blur
        node._cam_prev = (k - 1, H_prev)
        motion = node._motion(k, H_now)
        H_co = np.linalg.inv(H_now) @ core.world.transform_object_to_base()
        v, w = camera_twist(H_prev, H_now, TIME_STEP)
        assert v[0] == pytest.approx(1.0, rel=1e-6)
        np.testing.assert_array_equal(motion.v, v)
        np.testing.assert_array_equal(motion.omega, w)
        assert motion.depth == pytest.approx(float(H_co[2, 3]))
        job = RenderJob(job_id=1, step=k, scene=None, transform_camera_to_base=H_now,
                        intrinsics=K, motion=motion, lighting_gain=1.0, seed=0)
        out = FrameRenderer(realism.camera, lambda _job: render.copy()).render(job).pixels
        expected = motion_blur(render, v, w, float(H_co[2, 3]), K, realism.camera.exposure_time,
                               realism.camera.blur_tiles)
        assert np.array_equal(out, expected) and not np.array_equal(out, render)
    finally:
        node.close()
        core.close()
