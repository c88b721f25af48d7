"""The object-pose EKF (Sec. 3.2): kinematics, Jacobians, accuracy, consistency, timing."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from models.params import SCENARIO
from models.robot import Robot
from models.rotations import (
    homogeneous,
    matrix_from_quat,
    omega_matrix,
    quat_align_sign,
    quat_from_axis_angle,
    quat_from_matrix,
    quat_multiply,
    rot_x,
    rot_y,
    rotation_angle_between,
)
from services.estimator.ekf import (
    EstimatorError,
    FilterConfig,
    ObjectPoseFilter,
    Outcome,
    measurement_covariance,
    noise_jacobian,
    output_jacobian,
    state_rate,
    transition,
)

DT = 1e-3  # [s] joint-state period
SIGMA_POS = 2e-3  # [m] vision-like position noise (per axis)
SIGMA_ROT = np.deg2rad(0.3)  # [rad] vision-like rotation noise (per axis)
#: R matched to the simulated vision noise (6-entry form), and a tiny Q: the joint
#: velocities in these tests are exact, so the only process error is discretisation.
REALISTIC = FilterConfig(r_diag=(SIGMA_ROT**2,) * 3 + (SIGMA_POS**2,) * 3,
                         q_diag=(1e-6,) * 6)


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


class Motion:
    """Scripted camera motion q(t) = q0 + A sin(w t) (analytic qd), static object."""

    def __init__(self, robot: Robot, scale: float = 1.0,
                 rotation_object_to_camera: np.ndarray | None = None) -> None:
        self.robot = robot
        self.q0 = np.asarray(SCENARIO.q0_a)
        self.A = scale * np.deg2rad([10, 8, 10, 12, 10, 15, 20])
        self.w = 2.0 * np.array([1.1, 1.3, 0.9, 1.7, 1.2, 2.0, 1.5])  # [rad/s]
        H0c = robot.fk(self.q0, "camera")
        # object 0.4 m in front of the camera
        R = (rot_x(np.pi - 0.3) @ rot_y(0.2) if rotation_object_to_camera is None
             else rotation_object_to_camera)
        self.transform_object_to_base = H0c @ homogeneous(R, [0.02, -0.03, 0.4])

    def joint(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.q0 + self.A * np.sin(self.w * t), self.A * self.w * np.cos(self.w * t)

    def object_to_camera(self, t: float) -> np.ndarray:
        H0c = self.robot.fk(self.joint(t)[0], "camera")
        return np.linalg.inv(H0c) @ self.transform_object_to_base


def _noisy(H: np.ndarray, rng: np.random.Generator, sigma_pos: float = SIGMA_POS,
           sigma_rot: float = SIGMA_ROT) -> np.ndarray:
    """H_c^o with vision-like noise: rotation error in the object frame, position in c."""
    dtheta = rng.normal(0.0, sigma_rot, 3)
    angle = np.linalg.norm(dtheta)
    dq = quat_from_axis_angle(dtheta, angle) if angle > 0 else np.array([1.0, 0, 0, 0])
    out = H.copy()
    out[:3, :3] = H[:3, :3] @ matrix_from_quat(dq)
    out[:3, 3] = H[:3, 3] + rng.normal(0.0, sigma_pos, 3)
    return out


def _errors(H_est: np.ndarray, H_true: np.ndarray) -> tuple[float, float]:
    """(translation error [m], rotation error [rad]) between two poses."""
    return (float(np.linalg.norm(H_est[:3, 3] - H_true[:3, 3])),
            rotation_angle_between(H_est[:3, :3], H_true[:3, :3]))


def _run(filt: ObjectPoseFilter, motion: Motion, duration: float, rate: float | None,
         rng: np.random.Generator | None = None, t_start: float = 0.0,
         eval_after: float = 0.5) -> dict[str, list[float]]:
    """Joint states at 1 kHz, measurements at ``rate`` [Hz] on the joint-state grid."""
    out: dict[str, list[float]] = {"est": [], "raw": [], "est_rot": [], "raw_rot": []}
    every = None if rate is None else int(round(1.0 / (rate * DT)))
    for k in range(int(round(duration / DT)) + 1):
        t = t_start + k * DT
        filt.on_joint_state(t, *motion.joint(t))
        if every is not None and k % every == 0:
            H_true_co = motion.object_to_camera(t)
            H_meas = _noisy(H_true_co, rng) if rng is not None else H_true_co
            filt.on_measurement(t, H_meas)
            if t >= eval_after:
                e, r = _errors(H_meas, H_true_co)
                out["raw"].append(e)
                out["raw_rot"].append(r)
        if t >= eval_after and k % 10 == 0:
            est = filt.estimate(t)
            e, r = _errors(est.transform_object_to_base, motion.transform_object_to_base)
            out["est"].append(e)
            out["est_rot"].append(r)
    return out


# --------------------------------------------------------------------------------------
# kinematics and Jacobians
# --------------------------------------------------------------------------------------
def test_state_rate_matches_finite_differences_of_scripted_motion(robot: Robot) -> None:
    """f(x, u) (3.16a, derived sign) equals d/dt [r_c^o, d_c^o] of a moving camera."""
    motion = Motion(robot)
    filt = ObjectPoseFilter(robot=robot)
    h = 1e-6
    for t in (0.1, 0.37, 0.8):
        q, qd = motion.joint(t)
        u, _ = filt.camera_input(q, qd)

        def state(tt: float) -> np.ndarray:
            H_co = motion.object_to_camera(tt)
            H0c = robot.fk(motion.joint(tt)[0], "camera")
            return np.concatenate((quat_from_matrix(H_co[:3, :3]), H0c[:3, :3] @ H_co[:3, 3]))

        x = state(t)
        x_plus, x_minus = state(t + h), state(t - h)
        x_plus[:4] = quat_align_sign(x_plus[:4], x[:4])
        x_minus[:4] = quat_align_sign(x_minus[:4], x[:4])
        numeric = (x_plus - x_minus) / (2 * h)
        assert np.abs(u[:3]).max() > 0.1  # the camera really turns
        np.testing.assert_allclose(state_rate(x, u), numeric, atol=1e-6)
        # the printed (3.14), 1/2 Omega(omega_c) r with Omega of (3.13), turns the wrong way
        assert np.abs(0.5 * omega_matrix(u[:3]) @ x[:4] - numeric[:4]).max() > 1e-2


def test_transition_and_noise_jacobian_match_finite_differences() -> None:
    """Phi (3.19a) and the corrected G (3.19b) are the Jacobians of x + T_a f(x, u - w)."""
    rng = np.random.default_rng(1)
    x = np.concatenate((quat_from_axis_angle(rng.normal(size=3), 2.0), rng.normal(size=3)))
    u = rng.normal(size=6)
    dt = 1e-3

    def F(xx: np.ndarray, w: np.ndarray) -> np.ndarray:
        return xx + dt * state_rate(xx, u - w)

    h = 1e-6
    Phi, B = transition(u, dt)
    num_x = np.column_stack([(F(x + h * e, np.zeros(6)) - F(x - h * e, np.zeros(6))) / (2 * h)
                             for e in np.eye(7)])
    num_w = np.column_stack([(F(x, h * e) - F(x, -h * e)) / (2 * h) for e in np.eye(6)])
    np.testing.assert_allclose(Phi, num_x, atol=1e-9)
    np.testing.assert_allclose(noise_jacobian(x, dt), num_w, atol=1e-9)
    np.testing.assert_allclose(Phi @ x + B @ u, F(x, np.zeros(6)), atol=1e-12)


def test_output_jacobian_matches_finite_differences(robot: Robot) -> None:
    """The 6x7 output map Jacobian of (3.23) over [position, rotation vector in base]."""
    rng = np.random.default_rng(2)
    x = np.concatenate((quat_from_axis_angle(rng.normal(size=3), 2.5), rng.normal(size=3)))
    H0c = robot.fk(np.asarray(SCENARIO.q0_a), "camera")
    R0c = H0c[:3, :3]

    def out(xx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return H0c[:3, 3] + xx[4:], R0c @ matrix_from_quat(xx[:4] / np.linalg.norm(xx[:4]))

    p0, R0 = out(x)
    J = output_jacobian(x, R0c)
    h = 1e-7
    for j, e in enumerate(np.eye(7)):
        if j < 4:  # tangent perturbations only: the radial one is removed by normalising
            e = e - x[:4] @ e[:4] * np.concatenate((x[:4], np.zeros(3)))
        p1, R1 = out(x + h * e)
        dR = (R1 @ R0.T - R0 @ R1.T) / (2 * h)  # skew part of the base-frame rotation
        numeric = np.concatenate(((p1 - p0) / h, [dR[2, 1], dR[0, 2], dR[1, 0]]))
        np.testing.assert_allclose(J @ e, numeric, atol=1e-5)


def test_six_entry_r_maps_to_the_quaternion_noise() -> None:
    """R_k from 6 entries: its quaternion block is the covariance of sampled noise."""
    rng = np.random.default_rng(3)
    q = quat_from_axis_angle([0.3, -1.0, 0.5], 1.2)
    var = np.array([4e-4, 1e-4, 9e-4])
    R = measurement_covariance(tuple(var) + (1e-6,) * 3, q)
    samples = []
    for _ in range(20000):
        d = rng.normal(0.0, np.sqrt(var))
        samples.append(quat_multiply(q, quat_from_axis_angle(d, np.linalg.norm(d))) - q)
    tangent = np.eye(4) - np.outer(q, q)
    emp = np.cov(np.array(samples).T)
    np.testing.assert_allclose(tangent @ R[:4, :4] @ tangent, tangent @ emp @ tangent,
                               atol=4e-6)
    assert np.linalg.eigvalsh(R).min() > 0  # the radial term keeps S invertible
    iso = measurement_covariance((0.0016,) * 3 + (4e-4,) * 3, q)
    np.testing.assert_allclose(iso[:4, :4], 0.0004 * np.eye(4), atol=1e-15)


# --------------------------------------------------------------------------------------
# prediction
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("hold", ["average", "zoh"])
def test_prediction_follows_ground_truth_for_one_second(robot: Robot, hold: str) -> None:
    """Initialised with the true pose, 1 s of camera motion without measurements.

    Bounds: ZOH (the thesis' (3.17)) integrates v over each step with the value at its
    start, so the position drift is sum(T_a^2/2 a_k) ~= T_a/2 |v_c(1 s) - v_c(0)|
    (0.19 mm here); the default average hold is the trapezoidal rule, error
    ~ T * T_a^2 / 12 * max|d^2 v/dt^2| < 1 um for this ~1 m/s^3 motion.
    """
    motion = Motion(robot)
    filt = ObjectPoseFilter(FilterConfig(input_hold=hold), robot)
    filt.on_joint_state(0.0, *motion.joint(0.0))
    assert filt.on_measurement(0.0, motion.object_to_camera(0.0)) is Outcome.INITIALISED
    _run(filt, motion, 1.0, None, t_start=DT)
    est = filt.estimate()
    assert est.stamp == pytest.approx(1.0 + DT)
    e_pos, e_rot = _errors(est.transform_object_to_base, motion.transform_object_to_base)
    v0 = robot.frame_velocity(*motion.joint(0.0), "camera")
    v1 = robot.frame_velocity(*motion.joint(1.0 + DT), "camera")
    assert np.linalg.norm(v1[:3] - v0[:3]) > 0.2  # a real motion
    if hold == "zoh":
        bound_pos = 0.5 * DT * np.linalg.norm(v1[:3] - v0[:3])
        bound_rot = 0.5 * DT * np.linalg.norm(v1[3:] - v0[3:])
        assert e_pos == pytest.approx(bound_pos, rel=0.1)
        assert e_rot < 1.5 * bound_rot
    else:
        assert e_pos < 1e-6
        assert e_rot < np.deg2rad(1e-4)
    # the relative pose too (t_c^o and R_c^o)
    H_true = motion.object_to_camera(1.0 + DT)
    assert np.abs(est.transform_object_to_camera - H_true).max() < 1.5 * max(e_pos, e_rot) + 1e-9


# --------------------------------------------------------------------------------------
# measurements: accuracy, consistency, robustness
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("rate", [6.0, 30.0])
def test_estimate_beats_raw_measurements(robot: Robot, rate: float) -> None:
    """With vision-like noise (2 mm, 0.3 deg) the estimate error is below the raw one.

    Medians over 4 runs of 2 s, estimate sampled at 100 Hz from t = 0.5 s (i.e. also
    between measurements), raw error at each measurement after 0.5 s. Averaging n
    measurements gives ~1/sqrt(n): at 6 Hz n = 3..12, so the bound 0.7 has margin.
    """
    res: dict[str, list[float]] = {"est": [], "raw": [], "est_rot": [], "raw_rot": []}
    for seed in range(4):
        filt = ObjectPoseFilter(REALISTIC, robot)
        for key, values in _run(filt, Motion(robot), 2.0, rate,
                                np.random.default_rng(40 + seed)).items():
            res[key] += values
        # false rejections at the 0.999 gate: ~0.1 % of the measurements
        assert filt.counters["measurements_gated"] <= 1
    raw, est = np.median(res["raw"]), np.median(res["est"])
    raw_rot, est_rot = np.median(res["raw_rot"]), np.median(res["est_rot"])
    assert est < 0.7 * raw, (est, raw)
    assert est_rot < 0.7 * raw_rot, (est_rot, raw_rot)


def test_nees_is_chi_square_consistent(robot: Robot) -> None:
    """Average NEES over 80 runs at t = 1 s lies in the 99 % chi-square(6 M)/M interval.

    Filter R equals the simulated noise (REALISTIC); the 6-dim error is [position,
    rotation vector] in base against the published 6x6 covariance.
    """
    runs = 80
    nees = []
    motion = Motion(robot, scale=0.5)
    for seed in range(runs):
        filt = ObjectPoseFilter(REALISTIC, robot)
        _run(filt, motion, 1.0, 10.0, np.random.default_rng(1000 + seed), eval_after=2.0)
        est = filt.estimate()
        H, H_true = est.transform_object_to_base, motion.transform_object_to_base
        dR = H[:3, :3] @ H_true[:3, :3].T
        q = quat_from_matrix(dR)
        err = np.concatenate((H[:3, 3] - H_true[:3, 3], 2.0 * q[1:] * np.sign(q[0])))
        nees.append(err @ np.linalg.solve(est.covariance, err))
    lo, hi = chi2.ppf([0.005, 0.995], 6 * runs) / runs
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)


def test_outlier_is_rejected_and_counted(robot: Robot) -> None:
    """A 10 cm jump fails the chi-square gate; the estimate is unchanged."""
    motion = Motion(robot)
    filt = ObjectPoseFilter(REALISTIC, robot)
    _run(filt, motion, 0.5, 30.0, np.random.default_rng(5))
    before = filt.estimate()
    t = filt.time
    H = motion.object_to_camera(t)
    H[:3, 3] += [0.0, 0.0, 0.1]
    assert filt.on_measurement(t, H) is Outcome.GATED
    assert filt.counters["measurements_gated"] == 1
    assert filt.last_mahalanobis2 > REALISTIC.gate_threshold
    np.testing.assert_array_equal(filt.estimate().state, before.state)
    e_pos, _ = _errors(filt.estimate().transform_object_to_base, motion.transform_object_to_base)
    assert e_pos < 3e-3


def test_repeated_rejections_reinitialise(robot: Robot) -> None:
    """The object really moved by 10 cm: the 3rd consistent gated measurement
    (``reinit_support``) re-starts the filter."""
    motion = Motion(robot)
    filt = ObjectPoseFilter(REALISTIC, robot)
    _run(filt, motion, 0.3, 30.0, np.random.default_rng(6))
    outcomes = []
    for k in range(1, 4):
        t = 0.3 + 0.03 * k
        for j in range(30):
            filt.on_joint_state(t - 0.029 + j * DT, *motion.joint(t - 0.029 + j * DT))
        H = motion.object_to_camera(t)
        H[:3, 3] += [0.1, 0.0, 0.0]
        outcomes.append(filt.on_measurement(t, H))
    assert outcomes == [Outcome.GATED] * 2 + [Outcome.REINITIALISED]
    assert filt.counters["reinitialisations"] == 1


def test_delayed_measurement_is_applied_at_its_stamp(robot: Robot) -> None:
    """A measurement arriving 150 ms late equals an on-time one, not a naive late one.

    The gate is off here so that the naive late update (the camera moved ~3 cm since
    the exposure) is applied too and can be compared.
    """
    motion = Motion(robot)
    config = FilterConfig(r_diag=REALISTIC.r_diag, q_diag=REALISTIC.q_diag,
                          gate_probability=1.0)
    t_m = 0.6005  # between two joint states: exercises the split step
    H_m = _noisy(motion.object_to_camera(t_m), np.random.default_rng(70))
    stamps = np.round(np.arange(0.501, 0.751, DT), 9)

    def clone() -> ObjectPoseFilter:
        f = ObjectPoseFilter(config, robot)
        _run(f, motion, 0.5, 30.0, np.random.default_rng(7))
        return f

    on_time, late, naive = clone(), clone(), clone()
    for t in stamps:  # on time: a joint state exactly at t_m, then the measurement
        if t > t_m and on_time.time < t_m:
            on_time.on_joint_state(t_m, *motion.joint(t_m))
            assert on_time.on_measurement(t_m, H_m) is Outcome.ACCEPTED
        on_time.on_joint_state(t, *motion.joint(t))
    for f in (late, naive):
        for t in stamps:
            f.on_joint_state(t, *motion.joint(t))
    assert late.on_measurement(t_m, H_m) is Outcome.ACCEPTED
    assert naive.on_measurement(naive.time, H_m) is Outcome.ACCEPTED
    a, b, c = on_time.estimate(), late.estimate(), naive.estimate()
    d_late = np.abs(a.transform_object_to_base - b.transform_object_to_base).max()
    d_naive = np.abs(a.transform_object_to_base - c.transform_object_to_base).max()
    assert d_late < 1e-6
    assert d_naive > 1e-3
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-5, atol=1e-12)
    assert late.counters["replayed_predictions"] >= 150


def test_stale_and_deferred_measurements(robot: Robot) -> None:
    """Older than the horizon or than the last one: stale; newer than now: deferred."""
    motion = Motion(robot)
    filt = ObjectPoseFilter(REALISTIC, robot)
    assert filt.on_measurement(0.0, motion.object_to_camera(0.0)) is Outcome.STALE  # no q yet
    _run(filt, motion, 0.8, 10.0, np.random.default_rng(8))  # last measurement at 0.8
    assert filt.on_measurement(0.2, motion.object_to_camera(0.2)) is Outcome.STALE
    assert filt.on_measurement(0.75, motion.object_to_camera(0.75)) is Outcome.STALE
    assert filt.on_measurement(0.805, motion.object_to_camera(0.805)) is Outcome.DEFERRED
    assert filt.counters["measurements_accepted"] == 9
    for k in range(1, 11):
        filt.on_joint_state(0.8 + k * DT, *motion.joint(0.8 + k * DT))
    assert filt.counters["measurements_accepted"] == 10
    assert filt.counters["measurements_stale"] == 3


def test_validity_before_first_measurement_and_after_age_limit(robot: Robot) -> None:
    motion = Motion(robot)
    filt = ObjectPoseFilter(FilterConfig(max_age=0.3), robot)
    filt.on_joint_state(0.0, *motion.joint(0.0))
    assert filt.estimate() is None
    filt.on_measurement(0.0, motion.object_to_camera(0.0))
    assert filt.estimate().valid
    _run(filt, motion, 0.299, None, t_start=DT)
    assert filt.estimate().valid and filt.estimate().age == pytest.approx(0.3)
    assert not filt.estimate(now=0.31).valid  # age measured from "now"
    filt.on_joint_state(0.302, *motion.joint(0.302))
    assert not filt.estimate().valid and filt.estimate().age == pytest.approx(0.302)
    filt.on_measurement(0.302, motion.object_to_camera(0.302))
    assert filt.estimate().valid and filt.estimate().age == 0.0


@pytest.mark.parametrize("angle", [np.pi, -np.pi / 2])
def test_sign_flipping_measurement_quaternions(robot: Robot, angle: float) -> None:
    """Measured quaternions flip sign from image to image; the filter aligns them.

    R_c^o = R_x(angle). At a half-turn w ~ 0, and the measurement (3.10a)
    (``models.rotations.quat_from_matrix``, w >= 0) flips the sign from image to image;
    without the alignment the flipped ones fail the gate (innovation ~ 2). At -pi/2
    (|w| ~ |x|, where a largest-component sign would flip): handled too.
    """
    motion = Motion(robot, scale=0.05, rotation_object_to_camera=rot_x(angle))
    filt = ObjectPoseFilter(REALISTIC, robot)
    rng = np.random.default_rng(9)
    signs = set()
    reference = None
    for k in range(0, 1001):
        t = k * DT
        filt.on_joint_state(t, *motion.joint(t))
        if k % 33 == 0:
            H = _noisy(motion.object_to_camera(t), rng)
            q = quat_from_matrix(H[:3, :3])  # what the filter measures
            reference = q if reference is None else reference
            signs.add(float(np.sign(q @ reference)))
            assert filt.on_measurement(t, H) in (Outcome.INITIALISED, Outcome.ACCEPTED)
    if angle == np.pi:
        assert signs == {-1.0, 1.0}  # flips really happen
    e_pos, e_rot = _errors(filt.estimate().transform_object_to_base,
                           motion.transform_object_to_base)
    assert e_pos < 2e-3 and e_rot < np.deg2rad(0.3)
    assert abs(np.linalg.norm(filt.estimate().state[:4]) - 1.0) < 1e-12


def test_bad_input_raises_estimator_error(robot: Robot) -> None:
    filt = ObjectPoseFilter(robot=robot)
    with pytest.raises(EstimatorError):
        filt.on_joint_state(0.0, [np.nan] * 7, [0.0] * 7)
    with pytest.raises(EstimatorError):
        filt.on_joint_state(0.0, [0.0] * 6, [0.0] * 7)
    filt.on_joint_state(0.0, [0.0] * 7, [0.0] * 7)
    with pytest.raises(EstimatorError):
        filt.on_measurement(0.0, np.diag([2.0, 1.0, 1.0, 1.0]))  # not a rotation
    with pytest.raises(EstimatorError, match="6 or 7"):
        FilterConfig(r_diag=(1.0,) * 5)
    with pytest.raises(EstimatorError, match="valid"):
        ObjectPoseFilter(FilterConfig(camera_frame="nose"), robot)
    filt.on_joint_state(0.0, [0.0] * 7, [0.0] * 7)
    assert filt.counters["joint_states_stale"] == 1


@pytest.mark.parametrize("hold", ["average", "zoh"])
def test_composed_replay_equals_step_by_step_replay(robot: Robot, hold: str) -> None:
    """The closed-form replay (default) gives the 1 ms step-by-step results to rounding.

    Measurements every 33 ms arriving 120.5 ms late (between joint states: split
    steps), thesis Q (large: the state-dependent noise term matters) and the tuned one.
    Every history entry, also those filled in on demand, agrees to 1e-12 relative.
    """
    from dataclasses import replace

    motion = Motion(robot)
    for base in (FilterConfig(input_hold=hold), replace(REALISTIC, input_hold=hold)):
        filters = {}
        for mode in ("sequential", "composed"):
            f = ObjectPoseFilter(replace(base, replay=mode), robot)
            _run(f, motion, 0.3, 30.0, np.random.default_rng(7))
            rng = np.random.default_rng(3)
            for k in range(1, 401):
                t = round(0.3 + k * DT, 9)
                f.on_joint_state(t, *motion.joint(t))
                if k % 33 == 0 and k > 121:  # stamps after the last on-time one
                    t_m = t - 0.1205
                    assert f.on_measurement(t_m, _noisy(motion.object_to_camera(t_m), rng)) \
                        is Outcome.ACCEPTED
            filters[mode] = f
        seq, comp = filters["sequential"], filters["composed"]
        assert comp.counters == seq.counters
        assert len(comp._history) == len(seq._history)
        for a, b in zip(seq._history, comp._history, strict=True):
            b.materialise()
            assert a.t == b.t
            np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-12)
            np.testing.assert_allclose(b.P, a.P, rtol=0, atol=1e-12 * np.abs(a.P).max())
        cov = seq.estimate().covariance
        np.testing.assert_allclose(comp.estimate().covariance, cov, rtol=0,
                                   atol=1e-12 * np.abs(cov).max())


def test_replay_config_is_validated() -> None:
    with pytest.raises(EstimatorError, match="replay"):
        FilterConfig(replay="fast")


def test_a_false_first_measurement_is_never_valid_and_is_replaced(robot: Robot) -> None:
    """The first measurement is a false detection 20 cm off, then good and false ones
    alternate (false ones scattered): with ``min_confirmations = 3`` the false start is
    never a valid estimate; the good ones re-initialise the filter (``reinit_support``)
    and the estimate ends valid and within 2 mm of the truth."""
    motion = Motion(robot)
    filt = ObjectPoseFilter(FilterConfig(r_diag=REALISTIC.r_diag, q_diag=REALISTIC.q_diag,
                                         min_confirmations=3), robot)
    rng = np.random.default_rng(3)
    valid_while_wrong = 0
    for k in range(40):
        t = 0.1 * (k + 1)
        for j in range(100):
            filt.on_joint_state(t - 0.099 + j * DT, *motion.joint(t - 0.099 + j * DT))
        H = motion.object_to_camera(t).copy()
        if k % 2 == 0:  # a false detection 5-50 cm off in a random direction
            d = rng.normal(size=3)
            H[:3, 3] += (0.2 if k == 0 else rng.uniform(0.05, 0.5)) * d / np.linalg.norm(d)
        filt.on_measurement(t, H)
        est = filt.estimate()
        H_true = motion.transform_object_to_base
        err = np.linalg.norm(est.transform_object_to_base[:3, 3] - H_true[:3, 3])
        valid_while_wrong += int(est.valid and err > 0.01)
    assert valid_while_wrong == 0
    assert est.valid and err < 2e-3
    assert filt.counters["reinitialisations"] == 1
