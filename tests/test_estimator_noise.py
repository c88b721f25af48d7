"""The estimator's noise model of the realism profile (issue 13, item 4): Table A.5's
Q_k at the thesis' 125 us filter step scaled to our step, and the measurement
covariance that grows with the distance (pinhole model) against the constant R_k, on
the pure filter with synthetic measurements whose noise grows with the distance
(deterministic seeds). ``python -m tests.test_estimator_noise`` prints the comparison."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models.params import KALMAN
from services.estimator.ekf import (
    THESIS_FILTER_DT,
    EstimatorError,
    FilterConfig,
    ObjectPoseFilter,
    distance_measurement_covariance,
    q_diag_for_step,
)
from services.estimator.ekf.model import pinhole_sigmas

DT = 2e-3  # [s] joint-state period (Q_k is scaled to it; 2 ms keeps the test short)
T_END = 4.0  # [s] the approach: the camera comes from 1.5 m to 0.3 m
MEAS_PERIOD = 0.1  # [s]
H_OBJ = np.eye(4)
H_OBJ[:3, :3] = Rotation.from_euler("xyz", [170.0, 10.0, 35.0], degrees=True).as_matrix()
H_OBJ[:3, 3] = [0.03, -0.02, 1.5]
TRUE = {"pixel_noise": 0.5, "focal_px": 1122.98, "marker_baseline": 0.14}


class SliderRobot:
    """A camera on a prismatic joint q[0] along the base z axis, looking along +z (its
    frame parallel to the base): the depth of the object is 1.5 m - q[0]."""

    frames = {"camera": None}

    def fk(self, q, frame: str) -> np.ndarray:
        H = np.eye(4)
        H[2, 3] = float(np.asarray(q)[0])
        return H

    def jacobian(self, q, frame: str) -> np.ndarray:
        J = np.zeros((6, 7))
        J[2, 0] = 1.0  # [v; omega]: the slider moves the camera along z
        return J


def _slider(t: float) -> tuple[float, float]:
    """(q0 [m], qd0 [m/s]) of the approach: 0 -> 1.2 m, smooth."""
    tau = min(max(t / T_END, 0.0), 1.0)
    return 1.2 * (3 * tau**2 - 2 * tau**3), 1.2 * (6 * tau - 6 * tau**2) / T_END


def _measurement(rng: np.random.Generator, q0: float) -> np.ndarray:
    """H_c^o with the pinhole model's noise at its depth (camera frame)."""
    H_co = H_OBJ.copy()
    H_co[2, 3] -= q0
    lat, ax, rot = pinhole_sigmas(H_co[2, 3], **TRUE)
    H_co[:3, 3] += rng.normal(0.0, [lat, lat, ax])
    H_co[:3, :3] = H_co[:3, :3] @ Rotation.from_rotvec(rng.normal(0.0, rot, 3)).as_matrix()
    return H_co


def run_trial(config: FilterConfig, seed: int) -> dict[str, np.ndarray]:
    """One approach; per measurement from 1 s on: position and rotation errors of the
    estimate (3.23) and its NEES with the filter's 6x6 covariance [d, rotation]."""
    rng = np.random.default_rng(seed)
    f = ObjectPoseFilter(config, robot=SliderRobot())
    n_per_meas = round(MEAS_PERIOD / DT)
    pos, ang, nees = [], [], []
    for k in range(round(T_END / DT) + 1):
        t = k * DT
        q0, qd0 = _slider(t)
        f.on_joint_state(t, [q0, 0, 0, 0, 0, 0, 0], [qd0, 0, 0, 0, 0, 0, 0])
        if k % n_per_meas or k == 0:
            continue
        f.on_measurement(t, _measurement(rng, q0))
        est = f.estimate()
        if t < 1.0 - 1e-9 or est is None:
            continue
        H = est.transform_object_to_base
        e_p = H[:3, 3] - H_OBJ[:3, 3]
        e_r = Rotation.from_matrix(H[:3, :3] @ H_OBJ[:3, :3].T).as_rotvec()
        e = np.concatenate((e_p, e_r))
        pos.append(np.linalg.norm(e_p))
        ang.append(np.linalg.norm(e_r))
        nees.append(float(e @ np.linalg.solve(est.covariance, e)))
    return {"pos": np.asarray(pos), "ang": np.asarray(ang), "nees": np.asarray(nees)}


def compare(configs: dict[str, FilterConfig], seeds: range) -> dict[str, dict[str, float]]:
    """RMSE of position [mm] and rotation [deg] over the trials and measurements, the
    RMSE at the last measurement (0.3 m), and the mean NEES (6 when consistent)."""
    out = {}
    for name, cfg in configs.items():
        trials = [run_trial(cfg, s) for s in seeds]
        pos = np.concatenate([t["pos"] for t in trials])
        ang = np.concatenate([t["ang"] for t in trials])
        out[name] = {
            "rmse_pos_mm": float(np.sqrt(np.mean(pos**2)) * 1e3),
            "rmse_rot_deg": float(np.degrees(np.sqrt(np.mean(ang**2)))),
            "rmse_pos_final_mm": float(np.sqrt(np.mean([t["pos"][-1] ** 2 for t in trials]))
                                       * 1e3),
            "mean_nees": float(np.mean(np.concatenate([t["nees"] for t in trials]))),
        }
    return out


#: Q_k 1e-4 of Table A.5's: the object is static and the input exact here, so a small
#: process noise is the right model (the filter then averages instead of tracking)
SMALL_Q = (2.5e-4,) * 3 + (1e-3,) * 3
CONFIGS = {
    "constant R (default), Q A.5": FilterConfig(min_confirmations=1),
    "distance R, Q A.5": FilterConfig(min_confirmations=1, r_model="distance", **TRUE),
    "constant R (default), small Q": FilterConfig(min_confirmations=1, q_diag=SMALL_Q),
    "distance R, small Q": FilterConfig(min_confirmations=1, q_diag=SMALL_Q,
                                        r_model="distance", **TRUE),
}


# ------------------------------------------------------------------ Q_k scaling
def test_q_scales_linearly_with_the_step_for_a_random_walk() -> None:
    q = KALMAN.q_diag
    per_ms = q_diag_for_step(q, THESIS_FILTER_DT, 1e-3)
    np.testing.assert_allclose(per_ms, np.asarray(q) / 8.0)
    np.testing.assert_allclose(q_diag_for_step(per_ms, 1e-3, THESIS_FILTER_DT), q)
    assert THESIS_FILTER_DT == 125e-6


def _covariance_growth(config: FilterConfig, dt: float, n: int) -> np.ndarray:
    """P after n prediction steps of dt from P = 0 (static camera, initialised)."""
    f = ObjectPoseFilter(config, robot=SliderRobot())
    f.on_joint_state(0.0, np.zeros(7), np.zeros(7))
    f.on_measurement(0.0, H_OBJ)
    entry = f._history[-1]
    entry.P = np.zeros((7, 7))
    for k in range(1, n + 1):
        f.on_joint_state(k * dt, np.zeros(7), np.zeros(7))
    return f._history[-1].P


def test_table_a5_at_125_us_is_one_eighth_per_1_ms_step_and_step_invariant() -> None:
    thesis = FilterConfig(nominal_dt=THESIS_FILTER_DT)  # Table A.5 per 125 us step
    scaled = FilterConfig(q_diag=q_diag_for_step(KALMAN.q_diag, THESIS_FILTER_DT, 1e-3))
    today = FilterConfig()  # Table A.5 per 1 ms step (the default)
    P_thesis = _covariance_growth(thesis, 1e-3, 10)
    np.testing.assert_allclose(P_thesis, _covariance_growth(scaled, 1e-3, 10),
                               rtol=1e-9, atol=1e-18)
    np.testing.assert_allclose(_covariance_growth(today, 1e-3, 10), 8.0 * P_thesis,
                               rtol=1e-9, atol=1e-18)
    # the same 10 ms in 80 steps of the thesis' 125 us: the same position variance
    P_fine = _covariance_growth(thesis, THESIS_FILTER_DT, 80)
    np.testing.assert_allclose(np.diag(P_fine)[4:], np.diag(P_thesis)[4:], rtol=1e-9)
    # position variance after 10 ms: Q_v * nominal_dt * t = 10 * 125e-6 * 0.01
    np.testing.assert_allclose(np.diag(P_thesis)[4:], 10.0 * THESIS_FILTER_DT * 0.01,
                               rtol=1e-9)


# ------------------------------------------------------------- distance-dependent R
def test_the_pinhole_covariance_grows_with_z_and_z_squared() -> None:
    lat1, ax1, rot1 = pinhole_sigmas(0.5, **TRUE)
    lat2, ax2, rot2 = pinhole_sigmas(1.0, **TRUE)
    assert lat2 == pytest.approx(2 * lat1) and rot2 == pytest.approx(2 * rot1)
    assert ax2 == pytest.approx(4 * ax1)
    assert lat1 == pytest.approx(0.5 * 0.5 / 1122.98)
    assert ax1 == pytest.approx(0.25 * 0.5 / (1122.98 * 0.14))
    R0c = Rotation.from_euler("y", 90, degrees=True).as_matrix()  # optical axis = base -x
    q = np.array([1.0, 0.0, 0.0, 0.0])
    R = distance_measurement_covariance(q, [0.0, 0.0, 1.0], R0c, 0.5, 1122.98, 0.14)
    np.testing.assert_allclose(np.diag(R)[4:], [ax2**2, lat2**2, lat2**2], rtol=1e-9)
    np.testing.assert_allclose(np.diag(R)[1:4], [rot2**2 / 4] * 3, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(R) > 0)
    with pytest.raises(EstimatorError):
        FilterConfig(r_model="quadratic")
    with pytest.raises(EstimatorError):
        FilterConfig(r_model="distance", pixel_noise=0.0)


def test_constant_and_distance_r_on_measurements_whose_noise_grows_with_distance() -> None:
    """The distance model is consistent (NEES near 6; the constant R_k of Table A.5, a
    20 mm / 1.1 deg std, is far too pessimistic for this noise); with a small Q it is
    also the more accurate one, but with Table A.5's Q (a filter that tracks rather
    than averages) the pessimistic constant R smooths more and has the lower RMSE: why
    the default stays "constant" (docs/models.md)."""
    res = compare(CONFIGS, range(2))
    const, dist = res["constant R (default), Q A.5"], res["distance R, Q A.5"]
    const_s, dist_s = res["constant R (default), small Q"], res["distance R, small Q"]
    for d in (dist, dist_s):
        assert 2.0 < d["mean_nees"] < 18.0, res
    for c in (const, const_s):
        assert c["mean_nees"] < 0.5, res
    # (the RMSE over the whole approach favours the distance model too, 1.18 vs 1.41 mm
    # over 10 seeds, but 2 seeds are too few to tell: it is dominated by the far start)
    assert dist_s["rmse_pos_final_mm"] < const_s["rmse_pos_final_mm"], res
    assert const["rmse_pos_mm"] < dist["rmse_pos_mm"], res


if __name__ == "__main__":
    seeds = range(int(sys.argv[1]) if len(sys.argv) > 1 else 10)
    for name, r in compare(CONFIGS, seeds).items():
        print(f"{name}: " + ", ".join(f"{k} {v:.3f}" for k, v in r.items()))
