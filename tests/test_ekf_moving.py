"""The object-pose EKF with the constant-velocity model (issue 17): a moving object seen
from a moving camera, the velocity estimate, the prediction ahead, and the consistency
with the still model."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models.params import SCENARIO
from models.prediction import predict_pose
from models.robot import Robot
from models.rotations import (
    homogeneous,
    matrix_from_quat,
    quat_from_axis_angle,
    rot_x,
    rot_y,
    rot_z,
)
from services.estimator.ekf import EstimatorError, FilterConfig, ObjectPoseFilter, Outcome
from services.estimator.ekf.results import Estimate

DT = 1e-3  # [s] joint-state period
SIGMA_POS = 2e-3  # [m] vision-like position noise (per axis, camera frame)
SIGMA_ROT = np.deg2rad(0.3)  # [rad] vision-like rotation noise (per axis, object frame)
STILL = FilterConfig(r_diag=(SIGMA_ROT**2,) * 3 + (SIGMA_POS**2,) * 3, q_diag=(1e-6,) * 6)
MOVING = replace(STILL, motion_model="constant_velocity")
TURNING = replace(STILL, motion_model="constant_turn", planar=True)
#: (H_0^o, v_o [m/s, base], w_o [rad/s, base]) of the object at t [s]
ObjectMotion = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


class Camera:
    """The eye-in-hand camera on a scripted joint motion q(t) = q0 + A sin(w t)."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.q0 = np.asarray(SCENARIO.q0_a)
        self.A = 0.3 * np.deg2rad([10, 8, 10, 12, 10, 15, 20])
        self.w = 2.0 * np.array([1.1, 1.3, 0.9, 1.7, 1.2, 2.0, 1.5])  # [rad/s]
        #: the object's start: 0.4 m in front of the camera at q0
        self.start = robot.fk(self.q0, "camera") @ homogeneous(rot_x(np.pi - 0.3) @ rot_y(0.2),
                                                               [0.02, -0.03, 0.4])

    def joint(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.q0 + self.A * np.sin(self.w * t), self.A * self.w * np.cos(self.w * t)


def line(camera: Camera, velocity: tuple[float, float, float],
         step: tuple[float, float] | None = None) -> ObjectMotion:
    """Straight motion at ``velocity`` [m/s]; ``step`` (t_s [s], factor): the speed is
    multiplied by the factor from t_s on."""
    v0 = np.asarray(velocity, dtype=float)

    def at(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        H = camera.start.copy()
        if step is None or t <= step[0]:
            H[:3, 3] += v0 * t
            return H, v0, np.zeros(3)
        H[:3, 3] += v0 * step[0] + step[1] * v0 * (t - step[0])
        return H, step[1] * v0, np.zeros(3)
    return at


def arc(camera: Camera, speed: float, radius: float = 0.25) -> ObjectMotion:
    """The object translated (orientation kept) along a horizontal circle of ``radius``
    [m] at ``speed`` [m/s], starting tangent to the base x axis."""
    def at(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = speed * t / radius
        H = camera.start.copy()
        H[:3, 3] += [radius * np.sin(a), radius * (1.0 - np.cos(a)), 0.0]
        return H, speed * np.array([np.cos(a), np.sin(a), 0.0]), np.zeros(3)
    return at


def turntable(camera: Camera, speed: float, radius: float = 0.15) -> ObjectMotion:
    """On a plate turning about a vertical axis ``radius`` [m] to the left of the start:
    the origin on that circle at ``speed`` [m/s], the orientation turning with it."""
    def at(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = speed * t / radius
        H = camera.start.copy()
        H[:3, :3] = rot_z(a) @ H[:3, :3]
        H[:3, 3] += [radius * np.sin(a), radius * (1.0 - np.cos(a)), 0.0]
        return (H, speed * np.array([np.cos(a), np.sin(a), 0.0]),
                np.array([0.0, 0.0, speed / radius]))
    return at


def screw(camera: Camera, velocity: tuple[float, float, float],
          angular_velocity: tuple[float, float, float]) -> ObjectMotion:
    """A constant twist: turning at w about its own origin while it moves at v."""
    v, w = np.asarray(velocity, dtype=float), np.asarray(angular_velocity, dtype=float)

    def at(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        H = camera.start.copy()
        H[:3, :3] = Rotation.from_rotvec(w * t).as_matrix() @ H[:3, :3]
        H[:3, 3] += v * t
        return H, v, w
    return at


def _noisy(H: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """H_c^o with vision-like noise: rotation error in the object frame, position in c."""
    d = rng.normal(0.0, SIGMA_ROT, 3)
    out = H.copy()
    out[:3, :3] = H[:3, :3] @ matrix_from_quat(quat_from_axis_angle(d, np.linalg.norm(d)))
    out[:3, 3] = H[:3, 3] + rng.normal(0.0, SIGMA_POS, 3)
    return out


@dataclass
class Sample:
    """The estimate at t [s] and the truth then and 1 s later."""

    t: float
    est: Estimate
    truth: tuple[np.ndarray, np.ndarray, np.ndarray]
    truth_1s: np.ndarray  # H_0^o(t + 1 s)


def track(filt: ObjectPoseFilter, camera: Camera, motion: ObjectMotion, duration: float,
          rate: float, seed: int, t0: float = 0.0, noise: bool = True) -> list[Sample]:
    """Joint states at 1 kHz from t0, a measurement at ``rate`` [Hz] on the joint-state
    grid; the estimate sampled every 100 ms."""
    rng = np.random.default_rng(seed)
    every = int(round(1.0 / (rate * DT)))
    out = []
    for k in range(int(round(duration / DT)) + 1):
        t = t0 + k * DT
        q, qd = camera.joint(t)
        filt.on_joint_state(t, q, qd)
        if k % every == 0:
            H_co = np.linalg.inv(camera.robot.fk(q, "camera")) @ motion(t)[0]
            filt.on_measurement(t, _noisy(H_co, rng) if noise else H_co)
        if k % 100 == 0:
            out.append(Sample(t - t0, filt.estimate(), motion(t), motion(t + 1.0)[0]))
    return out


def _velocity_errors(samples: list[Sample], after: float) -> np.ndarray:
    """|v_est - v| [m/s] of the samples from ``after`` [s] on."""
    return np.array([np.linalg.norm(s.est.linear_velocity - s.truth[1])
                     for s in samples if s.t >= after - 1e-9])


def _prediction_errors(samples: list[Sample], after: float) -> np.ndarray:
    """Position error [m] of the pose predicted 1 s ahead (models.prediction; with the
    estimate's turn rate and 13x13 covariance from a constant-turn filter)."""
    out = []
    for s in samples:
        if s.t >= after - 1e-9:
            e = s.est
            H, _ = predict_pose(e.transform_object_to_base, e.linear_velocity,
                                e.angular_velocity, e.motion_covariance, 1.0,
                                turn_rate=e.turn_rate or 0.0)
            out.append(np.linalg.norm(H[:3, 3] - s.truth_1s[:3, 3]))
    return np.array(out)


# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("rate", [10.0, 20.0])
def test_the_velocity_of_a_line_converges_and_the_pose_is_predicted_ahead(
        robot: Robot, rate: float) -> None:
    """5 cm/s in a line (not along a base axis), 2 mm / 0.3 deg noise: from 2 s on the
    velocity is within 5 mm/s and the pose predicted 1 s ahead within 1 cm (seed 1:
    3.2 / 5.1 mm at 10 Hz, 2.8 / 4.1 mm at 20 Hz; over 8 seeds at most 4.9 mm/s and
    8.3 mm); the still model, which cannot know the motion, is 5 cm off 1 s ahead."""
    camera = Camera(robot)
    motion = line(camera, (0.03, -0.035, 0.015))  # |v| = 4.9 cm/s
    samples = track(ObjectPoseFilter(MOVING, robot), camera, motion, 4.0, rate, seed=1)
    assert _velocity_errors(samples, 2.0).max() < 5e-3
    assert _prediction_errors(samples, 2.0).max() < 1e-2
    still = track(ObjectPoseFilter(STILL, robot), camera, motion, 4.0, rate, seed=1)
    lag = [np.linalg.norm(s.est.transform_object_to_base[:3, 3] - s.truth_1s[:3, 3])
           for s in still if s.t >= 2.0]
    assert min(lag) > 0.04


def test_a_still_object_keeps_a_near_zero_velocity(robot: Robot) -> None:
    """The constant-velocity model on the thesis' still object: |v| below 5 mm/s and
    |w| below 0.01 rad/s from 2 s on (8 seeds: at most 4.7 mm/s, 6.5 mrad/s). The
    price of the velocity states is a noisier pose: a median error of 1.2-2.0 mm
    against the still model's 0.3-1.0 mm (8 seeds); bound: 1.5 mm more."""
    camera = Camera(robot)
    motion = line(camera, (0.0, 0.0, 0.0))
    moving = track(ObjectPoseFilter(MOVING, robot), camera, motion, 4.0, 10.0, seed=2)
    still = track(ObjectPoseFilter(STILL, robot), camera, motion, 4.0, 10.0, seed=2)
    late = [s for s in moving if s.t >= 2.0]
    assert max(np.linalg.norm(s.est.linear_velocity) for s in late) < 5e-3
    assert max(np.linalg.norm(s.est.angular_velocity) for s in late) < 0.01

    def pos_err(samples: list[Sample]) -> float:
        return float(np.median([np.linalg.norm(s.est.transform_object_to_base[:3, 3]
                                               - s.truth[0][:3, 3])
                                for s in samples if s.t >= 2.0]))
    assert pos_err(moving) < pos_err(still) + 1.5e-3


def test_a_speed_step_is_followed(robot: Robot) -> None:
    """5 cm/s, then 3 cm/s from t = 3 s (the benchmark's ``vary``): within 5 mm/s before
    the step and again 1.5 s after it (8 seeds: at most 4.7 and 4.1 mm/s), and no
    re-initialisation: the step is followed, not mistaken for a moved object (right
    after it the chi-square gate may reject one or two measurements, d2 ~ 23 > 22.5:
    2 of 8 seeds)."""
    camera = Camera(robot)
    motion = line(camera, (0.05, 0.0, 0.0), step=(3.0, 0.6))
    filt = ObjectPoseFilter(MOVING, robot)
    samples = track(filt, camera, motion, 6.0, 10.0, seed=3)
    before = [s for s in samples if 2.0 <= s.t <= 3.0]
    assert max(np.linalg.norm(s.est.linear_velocity - s.truth[1]) for s in before) < 5e-3
    assert _velocity_errors(samples, 4.5).max() < 5e-3
    assert filt.counters["reinitialisations"] == 0
    assert filt.counters["measurements_gated"] <= 2
    # the step really is seen: 2 cm/s change right after it
    at_step = [s for s in samples if 3.05 <= s.t <= 3.15]
    assert np.linalg.norm(at_step[0].est.linear_velocity - at_step[0].truth[1]) > 0.01


def test_an_arc_is_tracked(robot: Robot) -> None:
    """A 0.25 m-radius arc at 3 cm/s (the benchmark's ``circular``, 0.0036 m/s^2
    centripetal, which the model does not know) at 10 Hz: velocity within 7 mm/s from
    2 s on, the pose 1 s ahead within 7 mm in the median and 12 mm at most (its
    curvature alone bends the path 1.8 mm away; 8 seeds: at most 6.0 mm/s, medians
    5.1-6.1 mm, at most 10.7 mm; at 20 Hz at most 8.5 mm)."""
    camera = Camera(robot)
    samples = track(ObjectPoseFilter(MOVING, robot), camera, arc(camera, 0.03), 6.0, 10.0,
                    seed=4)
    assert _velocity_errors(samples, 2.0).max() < 7e-3
    ahead = _prediction_errors(samples, 2.0)
    assert np.median(ahead) < 7e-3 and ahead.max() < 1.2e-2


def test_a_turning_object_gives_its_angular_velocity(robot: Robot) -> None:
    """Turning at 0.2 rad/s (a turntable's rate at 3 cm/s, 0.15 m) while moving at
    3 cm/s: w within 0.01 rad/s from 2 s on and the orientation 1 s ahead within 1 deg
    (8 seeds: at most 6.6 mrad/s, 0.72 deg); the still model's is 11 deg off."""
    camera = Camera(robot)
    motion = screw(camera, (0.0, 0.03, 0.0), (0.0, 0.05, 0.2))
    samples = track(ObjectPoseFilter(MOVING, robot), camera, motion, 4.0, 10.0, seed=5)
    late = [s for s in samples if s.t >= 2.0]
    assert max(np.linalg.norm(s.est.angular_velocity - s.truth[2]) for s in late) < 0.01
    for s in late:
        e = s.est
        H, _ = predict_pose(e.transform_object_to_base, e.linear_velocity,
                            e.angular_velocity, e.motion_covariance, 1.0)
        turned = Rotation.from_matrix(H[:3, :3] @ s.truth_1s[:3, :3].T).magnitude()
        assert turned < np.deg2rad(1.0)
        still = Rotation.from_matrix(e.transform_object_to_base[:3, :3]
                                     @ s.truth_1s[:3, :3].T).magnitude()
        assert still > np.deg2rad(10.0)


def test_the_constant_turn_follows_a_turntable(robot: Robot) -> None:
    """A plate at 0.10 m/s on 0.15 m (0.67 rad/s, the task ``turntable:0.10``), 10 Hz:
    the turn rate within 0.05 rad/s from 3 s on and the pose 1 s ahead within 4 mm in
    the median, 10 mm at most (4 seeds: medians 2.3-3.2 mm, at most 9.3 mm, turn rate
    at most 0.039 rad/s off); the constant-velocity filter is 63-68 mm off in the median."""
    camera = Camera(robot)
    turning = track(ObjectPoseFilter(TURNING, robot), camera, turntable(camera, 0.10), 6.0,
                    10.0, seed=0)
    late = [s for s in turning if s.t >= 3.0]
    assert max(abs(s.est.turn_rate - 0.10 / 0.15) for s in late) < 0.05
    ahead = _prediction_errors(turning, 3.0)
    assert np.median(ahead) < 4e-3 and ahead.max() < 1e-2
    straight = track(ObjectPoseFilter(replace(TURNING, motion_model="constant_velocity"),
                                      robot), camera, turntable(camera, 0.10), 6.0, 10.0,
                     seed=0)
    assert np.median(_prediction_errors(straight, 3.0)) > 3e-2


def test_the_constant_turn_bends_the_prediction_along_an_arc(robot: Robot) -> None:
    """The benchmark's circular (3 cm/s on 0.25 m, 0.12 rad/s) at 10 Hz: the pose 1 s
    ahead better than the constant-velocity filter's on the same measurements (4 seeds:
    medians 2.9-3.3 mm against 4.4-5.6 mm), and on a line the turn rate stays small
    (4 seeds: at most 0.054 rad/s off from 3 s on, a 1.3 mm bend over 1 s at 5 cm/s)."""
    camera = Camera(robot)
    turning = track(ObjectPoseFilter(TURNING, robot), camera, arc(camera, 0.03), 6.0, 10.0,
                    seed=0)
    straight = track(ObjectPoseFilter(replace(TURNING, motion_model="constant_velocity"),
                                      robot), camera, arc(camera, 0.03), 6.0, 10.0, seed=0)
    on_turn, on_line = _prediction_errors(turning, 3.0), _prediction_errors(straight, 3.0)
    assert np.median(on_turn) < 4e-3 and np.median(on_turn) < 0.7 * np.median(on_line)
    e = turning[-1].est
    assert e.state.shape == (14,) and e.turn_rate == e.state[13]
    C = e.motion_covariance
    assert C.shape == (13, 13)
    np.testing.assert_array_equal(C, C.T)
    free = [0, 1, 2, 3, 4, 5, 6, 7, 11, 12]  # planar: v_z, w_x, w_y stay exactly 0
    assert np.linalg.eigvalsh(C[np.ix_(free, free)]).min() > 0.0
    assert not C[8].any() and not C[9].any() and not C[10].any()
    line_samples = track(ObjectPoseFilter(TURNING, robot), camera,
                         line(camera, (0.05, 0.0, 0.0)), 6.0, 10.0, seed=0)
    assert max(abs(s.est.turn_rate) for s in line_samples if s.t >= 3.0) < 0.06
    assert np.median(_prediction_errors(line_samples, 3.0)) < 4e-3


def test_without_velocity_noise_it_reproduces_the_still_filter(robot: Robot) -> None:
    """The consistency invariant: the 13-state filter with v_o = w_o = 0, no process
    noise on them and no initial variance gives the 7-state filter's pose, covariance
    and outcomes (to rounding), through delayed measurements (replay), an outlier
    (gate) and a re-initialisation."""
    camera = Camera(robot)
    motion = line(camera, (0.0, 0.0, 0.0))
    frozen = replace(MOVING, q_linear_acceleration=0.0, q_angular_acceleration=0.0,
                     initial_linear_velocity_variance=0.0,
                     initial_angular_velocity_variance=0.0)
    filters = (ObjectPoseFilter(STILL, robot), ObjectPoseFilter(frozen, robot))
    rng = np.random.default_rng(6)
    outcomes: tuple[list, list] = ([], [])
    for k in range(1201):
        t = round(k * DT, 9)
        q, qd = camera.joint(t)
        H_co = np.linalg.inv(robot.fk(q, "camera")) @ motion(t)[0]
        m = None
        if k % 50 == 0 and k >= 100:  # measured 80.5 ms before now: a replay
            t_m = t - 0.0805
            H_m = np.linalg.inv(robot.fk(camera.joint(t_m)[0], "camera")) @ motion(t_m)[0]
            m = (t_m, _noisy(H_m, rng))
            if k in (400, 800, 850, 900):  # an outlier, then three: a re-initialisation
                m[1][:3, 3] += [0.0, 0.1, 0.0] if k == 400 else [0.1, 0.0, 0.0]
        for f, out in zip(filters, outcomes, strict=True):
            f.on_joint_state(t, q, qd)
            if k == 0:
                out.append(f.on_measurement(t, H_co))
            if m is not None:
                out.append(f.on_measurement(*m))
        a, b = (f.estimate() for f in filters)
        np.testing.assert_allclose(b.transform_object_to_base, a.transform_object_to_base,
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.covariance, a.covariance, rtol=0,
                                   atol=1e-12 * np.abs(a.covariance).max())
        np.testing.assert_array_equal(b.linear_velocity, 0.0)
        np.testing.assert_array_equal(b.motion_covariance[6:, :], 0.0)
    assert outcomes[0] == outcomes[1]
    assert Outcome.GATED in outcomes[0] and Outcome.REINITIALISED in outcomes[0]
    assert filters[1].counters == filters[0].counters


def test_a_delayed_measurement_is_applied_at_its_stamp(robot: Robot) -> None:
    """150 ms late equals on time (the replay of the inputs, step by step for this
    model), velocities and 12x12 covariance included (to the interpolation of q at the
    stamp, as for the still model)."""
    camera = Camera(robot)
    motion = line(camera, (0.05, 0.02, 0.0))
    t_m = 1.0005  # between two joint states: the split step
    H_m = _noisy(np.linalg.inv(robot.fk(camera.joint(t_m)[0], "camera")) @ motion(t_m)[0],
                 np.random.default_rng(70))
    stamps = np.round(np.arange(1.001, 1.151, DT), 9)
    on_time, late = (ObjectPoseFilter(MOVING, robot) for _ in range(2))
    for f in (on_time, late):
        track(f, camera, motion, 1.0, 10.0, seed=7)
    for t in stamps:
        if t > t_m and on_time.time < t_m:
            on_time.on_joint_state(t_m, *camera.joint(t_m))
            assert on_time.on_measurement(t_m, H_m) is Outcome.ACCEPTED
        on_time.on_joint_state(t, *camera.joint(t))
    for t in stamps:
        late.on_joint_state(t, *camera.joint(t))
    assert late.on_measurement(t_m, H_m) is Outcome.ACCEPTED
    a, b = on_time.estimate(), late.estimate()
    np.testing.assert_allclose(b.transform_object_to_base, a.transform_object_to_base,
                               atol=1e-6)
    np.testing.assert_allclose(b.linear_velocity, a.linear_velocity, atol=1e-6)
    np.testing.assert_allclose(b.motion_covariance, a.motion_covariance, rtol=1e-6,
                               atol=1e-15)
    assert late.counters["replayed_predictions"] >= 150


def test_a_reinitialisation_restarts_the_velocity_at_rest(robot: Robot) -> None:
    """The object is moved 10 cm: the third consistent rejected measurement re-starts
    the filter with v_o = w_o = 0 and the initial variances (plus the noise since)."""
    camera = Camera(robot)
    motion = line(camera, (0.05, 0.0, 0.0))
    filt = ObjectPoseFilter(MOVING, robot)
    track(filt, camera, motion, 1.0, 10.0, seed=8)
    assert np.linalg.norm(filt.estimate().linear_velocity) > 0.03
    outcomes = []
    for k in range(1, 4):
        t = round(1.0 + 0.1 * k, 9)
        for j in range(99, -1, -1):
            filt.on_joint_state(round(t - j * DT, 9), *camera.joint(t - j * DT))
        H = np.linalg.inv(robot.fk(camera.joint(t)[0], "camera")) @ motion(t)[0]
        H[:3, 3] += [0.0, 0.1, 0.0]
        outcomes.append(filt.on_measurement(t, H))
    assert outcomes == [Outcome.GATED] * 2 + [Outcome.REINITIALISED]
    est = filt.estimate()
    np.testing.assert_array_equal(est.linear_velocity, 0.0)
    np.testing.assert_array_equal(est.angular_velocity, 0.0)
    np.testing.assert_allclose(np.diag(est.motion_covariance)[6:],
                               [MOVING.initial_linear_velocity_variance] * 3
                               + [MOVING.initial_angular_velocity_variance] * 3)


def test_the_estimate_carries_the_motion_only_with_the_moving_model(robot: Robot) -> None:
    """Still: no velocities; constant velocity: v_o, w_o (state 13) and a symmetric,
    positive definite 12x12 covariance whose top-left 6x6 is the pose covariance."""
    camera = Camera(robot)
    motion = line(camera, (0.05, 0.0, 0.0))
    still = ObjectPoseFilter(STILL, robot)
    track(still, camera, motion, 0.3, 10.0, seed=9)
    e = still.estimate()
    assert e.linear_velocity is None and e.angular_velocity is None
    assert e.motion_covariance is None and e.state.shape == (7,)
    moving = ObjectPoseFilter(MOVING, robot)
    track(moving, camera, motion, 0.3, 10.0, seed=9)
    e = moving.estimate()
    assert e.state.shape == (13,)
    np.testing.assert_array_equal(e.linear_velocity, e.state[7:10])
    np.testing.assert_array_equal(e.angular_velocity, e.state[10:])
    C = e.motion_covariance
    assert C.shape == (12, 12)
    np.testing.assert_array_equal(C, C.T)
    np.testing.assert_array_equal(C[:6, :6], e.covariance)
    assert np.linalg.eigvalsh(C).min() > 0.0


def test_the_motion_model_is_validated() -> None:
    with pytest.raises(EstimatorError, match="motion_model"):
        FilterConfig(motion_model="ballistic")
    with pytest.raises(EstimatorError, match="q_linear_acceleration"):
        FilterConfig(q_linear_acceleration=-1.0)
    with pytest.raises(EstimatorError, match="initial_angular_velocity_variance"):
        FilterConfig(initial_angular_velocity_variance=float("nan"))
    assert not FilterConfig().moving and MOVING.moving and not MOVING.turning
    assert TURNING.moving and TURNING.turning
    with pytest.raises(EstimatorError, match="q_turn_acceleration"):
        FilterConfig(q_turn_acceleration=-1.0)


def test_a_planar_filter_keeps_the_out_of_plane_velocities_at_zero(robot: Robot) -> None:
    """``planar`` (a conveyor, a turntable): v_z, w_x, w_y stay exactly 0 (no noise, no
    initial variance), and the in-plane motion is tracked at least as well as by the
    full filter, whose v_z and w_x, w_y wander with the noise."""
    camera = Camera(robot)
    motion = line(camera, (0.03, -0.035, 0.0))
    planar = track(ObjectPoseFilter(replace(MOVING, planar=True), robot), camera, motion,
                   4.0, 10.0, seed=2)
    full = track(ObjectPoseFilter(MOVING, robot), camera, motion, 4.0, 10.0, seed=2)
    for s in planar:
        assert s.est.linear_velocity[2] == 0.0
        assert np.all(s.est.angular_velocity[:2] == 0.0)
    assert max(abs(s.est.linear_velocity[2]) for s in full) > 1e-4
    assert _velocity_errors(planar, 2.0).max() <= _velocity_errors(full, 2.0).max() + 1e-3
    assert _prediction_errors(planar, 2.0).max() < 1e-2
