"""Extended Kalman filter (3.22) of the object pose relative to the eye-in-hand camera.

The pure core of the estimator service (Sec. 3.2): no bus, no threads. It implements
(3.16)-(3.23) on top of :class:`filterpy.kalman.ExtendedKalmanFilter` (filterpy does the
predict and update algebra); the model and Jacobians are in
:mod:`services.estimator.ekf.model`, the measurement-replay history in
:mod:`services.estimator.ekf.history`. Beyond the thesis (why: docs/estimator.md):

* the held input over a step is the mean of both ends, or the thesis' zero-order hold;
  Q_k is per step of ``nominal_dt`` and scaled by ``nominal_dt / T_a``;
* the measured quaternion is aligned with the state (q.r >= 0) before every update,
  the state re-normalised and P projected on the tangent space after it;
* two innovation gates (chi-square and distance), either one rejects; consistent
  rejections re-initialise the filter; ``min_confirmations`` delays validity;
* a measurement is applied at its exposure stamp (q interpolated between joint
  states) and the later inputs are replayed; too old: stale; too new: deferred;
* output (3.23) at the newest joint state with the 6x6 covariance ``J P J^T``; valid
  while the newest accepted measurement is at most ``max_age`` old;
* ``motion_model="constant_velocity"`` (issue 17): the object's twist in the state
  (:mod:`~.moving`, 13; ``"constant_turn"``: 14, with v's turn rate), measured through
  the pose only; the estimate carries the velocities and their covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray

from models.robot import Robot
from models.rotations import (
    homogeneous,
    matrix_from_quat,
    quat_from_matrix,
    rotation_angle_between,
)
from services.estimator.ekf.config import FilterConfig
from services.estimator.ekf.history import Entry, History, compose_replay
from services.estimator.ekf.model import (
    E3,
    E7,
    distance_measurement_covariance,
    measurement_covariance,
    output_jacobian,
    project_to_tangent,
    xi_left,
)
from services.estimator.ekf.moving import (
    MOVING_INPUT_DIM,
    MOVING_STATE_DIM,
    TURNING_STATE_DIM,
    MovingEKF,
    moving_initial_state,
    moving_input,
    moving_measurement,
    moving_measurement_jacobian,
    moving_output_jacobian,
    moving_process_noise,
    moving_transition_jacobian,
)
from services.estimator.ekf.results import Estimate, Outcome
from services.estimator.errors import EstimatorError

__all__ = ["ObjectPoseFilter"]

FloatArray = NDArray[np.float64]


@dataclass
class _Pending:
    """A measurement newer than the newest joint state, applied when they catch up."""

    t: float  # [s] exposure stamp
    transform_object_to_camera: FloatArray  # 4x4 H_c^o


def _counters() -> dict[str, int]:
    return {k: 0 for k in ("joint_states", "joint_states_stale", "predictions",
                           "replayed_predictions", "measurements_accepted",
                           "measurements_gated", "measurements_gated_chi2",
                           "measurements_gated_distance", "measurements_stale",
                           "measurements_deferred",
                           "initialisations", "reinitialisations")}


class ObjectPoseFilter:
    """EKF (3.22) of the object pose from camera-pose measurements and joint states.

    Usage: feed every joint state with :meth:`on_joint_state` (prediction, (3.22d-g)),
    every vision pose with :meth:`on_measurement` (update at its exposure stamp,
    (3.22a-c)), read :meth:`estimate` (3.23). Not thread-safe: the node holds a lock.

    Args:
        config: tuning; default Table A.5 values.
        robot: kinematic model for the camera Jacobian and pose; default ``Robot()``.
    """

    def __init__(self, config: FilterConfig | None = None, robot: Robot | None = None) -> None:
        self.config = config or FilterConfig()
        self.robot = robot or Robot()
        if self.config.camera_frame not in self.robot.frames:
            raise EstimatorError(f"unknown camera frame {self.config.camera_frame!r}; "
                                 f"valid: {sorted(self.robot.frames)}")
        self._q_diag = np.asarray(self.config.q_diag, dtype=float)
        self._moving = self.config.moving
        if self._moving:  # x (13; 14 turning), u with R_c^0 (15), y = C x (7)
            cfg, turning = self.config, self.config.turning
            self._kf: ExtendedKalmanFilter = MovingEKF(
                dim_x=TURNING_STATE_DIM if turning else MOVING_STATE_DIM, dim_z=7,
                dim_u=MOVING_INPUT_DIM)
            lin, ang = cfg.velocity_axes()  # planar: v_z, w_x, w_y stay 0
            self._q_moving = np.concatenate((self._q_diag, cfg.q_linear_acceleration * lin,
                                             cfg.q_angular_acceleration * ang,
                                             [cfg.q_turn_acceleration] if turning else []))
            self._h_jacobian, self._h = moving_measurement_jacobian, moving_measurement
        else:
            self._kf = ExtendedKalmanFilter(dim_x=7, dim_z=7, dim_u=6)
            self._h_jacobian, self._h = _identity_jacobian, _hx
        self._gate = self.config.gate_threshold
        self._history = History()
        self._pending: list[_Pending] = []
        self._last_measurement_t: float | None = None  # newest applied (any outcome but stale)
        self._last_accepted_t: float | None = None
        self._rejected: list[FloatArray] = []  # H_0^o of the rejections in a row (newest last)
        self._confirmations = 0  # accepted measurements since the last (re-)initialisation
        self._camera_cache: tuple[float, FloatArray] | None = None
        self.counters = _counters()
        self.last_mahalanobis2: float | None = None  # squared distance of the last test
        #: (|position innovation| [m], rotation innovation [rad]) of the last test
        self.last_innovation: tuple[float, float] | None = None

    # ------------------------------------------------------------------ properties
    @property
    def initialised(self) -> bool:
        """True once the first measurement set x_0."""
        return bool(self._history) and self._history[-1].x is not None

    @property
    def time(self) -> float | None:
        """Stamp [s] of the newest joint state (the time of the state), None before one."""
        return self._history.stamps[-1] if self._history else None

    # ------------------------------------------------------------------ inputs
    def camera_input(self, q: ArrayLike, qd: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """u (3.15) from the model Jacobian: ([omega_c (camera), v_c (base)], H_0^c)."""
        H0c = self.robot.fk(q, self.config.camera_frame)
        twist = self.robot.jacobian(q, self.config.camera_frame) @ np.asarray(qd, float)
        return np.concatenate((H0c[:3, :3].T @ twist[3:], twist[:3])), H0c

    def _input(self, q: FloatArray, qd: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The model's input at a joint state and H_0^c: u (3.15), with vec(R_c^0) appended
        for the constant-velocity model (:func:`~.moving.moving_input`)."""
        u, H0c = self.camera_input(q, qd)
        if self._moving:
            u = moving_input(u, H0c[:3, :3])
        return u, H0c

    def on_joint_state(self, stamp: float, q: ArrayLike, qd: ArrayLike) -> None:
        """Predict the state to ``stamp`` [s] with the joint state (q [rad], qd [rad/s]).

        A stamp not newer than the previous one is counted as stale and ignored.
        Raises :class:`EstimatorError` for non-finite or wrongly shaped input.
        """
        q = _vector(q, "q")
        qd = _vector(qd, "qd")
        if not math.isfinite(stamp):
            raise EstimatorError(f"stamp must be finite, got {stamp}")
        stamps = self._history.stamps
        if stamps and stamp <= stamps[-1]:
            self.counters["joint_states_stale"] += 1
            return
        u, H0c = self._input(q, qd)
        self.counters["joint_states"] += 1
        entry = Entry(stamp, q, qd, u, None, None)
        if stamps:
            prev = self._history.entries[-1]
            if prev.x is not None:
                entry.x, entry.P = self._predict(prev, entry)
                self.counters["predictions"] += 1
        self._history.append(entry)
        self._camera_cache = (stamp, H0c)
        self._history.trim(self.config.history_horizon)
        if self._pending and self._pending[0].t <= stamp:
            ready = [p for p in self._pending if p.t <= stamp]
            self._pending = [p for p in self._pending if p.t > stamp]
            for p in ready:
                self._apply(p.t, p.transform_object_to_camera)

    def camera_pose_at(self, stamp: float) -> FloatArray | None:
        """H_0^c at ``stamp`` [s] from the joint states kept (q interpolated between the
        two around it), None outside them."""
        stamps = self._history.stamps
        if not stamps or not math.isfinite(stamp) or not stamps[0] <= stamp <= stamps[-1]:
            return None
        i = self._history.index_at(stamp)
        base = self._history[i]
        q = base.q
        if stamp > base.t:
            nxt = self._history[i + 1]
            a = (stamp - base.t) / (nxt.t - base.t)
            q = (1.0 - a) * base.q + a * nxt.q
        return self.robot.fk(q, self.config.camera_frame)

    # ------------------------------------------------------------------ measurements
    def on_measurement(self, stamp: float, transform_object_to_camera: ArrayLike) -> Outcome:
        """Measurement update with the vision pose H_c^o = [R_c^o | t_c^o] (3.6) at ``stamp``.

        ``stamp`` is the exposure time [s]; the update is applied there (time
        alignment) with y = [quat(R_c^o) (3.10a), R_0^c(stamp) t_c^o]. Returns what was
        done; raises :class:`EstimatorError` for a non-finite or non-rigid transform.
        """
        H = _rigid(transform_object_to_camera)
        if not math.isfinite(stamp):
            raise EstimatorError(f"stamp must be finite, got {stamp}")
        if not self._history or self._stale(stamp):
            self.counters["measurements_stale"] += 1
            return Outcome.STALE
        if stamp > self._history.stamps[-1]:
            if len(self._pending) >= self.config.max_pending:
                self.counters["measurements_stale"] += 1
                return Outcome.STALE
            self._pending.append(_Pending(stamp, H))
            self._pending.sort(key=lambda p: p.t)
            self.counters["measurements_deferred"] += 1
            return Outcome.DEFERRED
        return self._apply(stamp, H)

    def _stale(self, stamp: float) -> bool:
        stamps = self._history.stamps
        if stamp < stamps[0] or stamp < stamps[-1] - self.config.history_horizon:
            return True
        return self._last_measurement_t is not None and stamp < self._last_measurement_t

    def _apply(self, stamp: float, H_co: FloatArray) -> Outcome:
        """Restore the state at ``stamp``, update (3.22a-c) or initialise, replay to now."""
        if self._stale(stamp):
            self.counters["measurements_stale"] += 1
            return Outcome.STALE
        i = self._history.index_at(stamp)
        base = self._history[i]
        base.materialise()
        # the joint state at the stamp: q interpolated, u interpolated (or held)
        if stamp > base.t:
            nxt = self._history[i + 1]
            a = (stamp - base.t) / (nxt.t - base.t)
            q_m = (1.0 - a) * base.q + a * nxt.q
            qd_m = (1.0 - a) * base.qd + a * nxt.qd
            u_m, H0c = self._input(q_m, qd_m)
            if self.config.input_hold == "zoh":
                u_m = base.u
            entry = Entry(stamp, q_m, qd_m, u_m, None, None)
            if base.x is not None:
                entry.x, entry.P = self._predict(base, entry)
                self.counters["replayed_predictions"] += 1
            nxt.step = nxt.packed = None  # its predecessor changes
            self._history.insert(i + 1, entry)
            i += 1
        else:
            entry = base
            H0c = self.robot.fk(entry.q, self.config.camera_frame)
        y = np.concatenate((quat_from_matrix(H_co[:3, :3]), H0c[:3, :3] @ H_co[:3, 3]))
        self._last_measurement_t = stamp
        if entry.x is None:
            outcome = Outcome.INITIALISED
            self.counters["initialisations"] += 1
        else:
            outcome = self._update(entry, y, H_co, H0c)
            if outcome is Outcome.GATED:
                self.counters["measurements_gated"] += 1
                if not self._reinitialise_after(H0c @ H_co):
                    return outcome
                outcome = Outcome.REINITIALISED
                self.counters["reinitialisations"] += 1
        if outcome is not Outcome.ACCEPTED:  # (re-)initialise: x_0 = y_k, P_0
            cfg = self.config
            P0 = (E7.copy() if cfg.initial_covariance == "identity"
                  else self.measurement_covariance(y[:4], H_co, H0c))
            if self._moving:  # at rest, with the velocities' initial variances
                lin, ang = cfg.velocity_axes()
                entry.x, entry.P = moving_initial_state(
                    y, P0, cfg.initial_linear_velocity_variance * lin,
                    cfg.initial_angular_velocity_variance * ang,
                    cfg.initial_turn_rate_variance if cfg.turning else None)
            else:
                entry.x, entry.P = y.copy(), P0
            project_to_tangent(entry.x, entry.P)
        self._rejected.clear()
        self._last_accepted_t = stamp
        self._confirmations = 1 if outcome is not Outcome.ACCEPTED else self._confirmations + 1
        self.counters["measurements_accepted"] += 1
        self._replay(i)
        return outcome

    def measurement_covariance(self, quat: FloatArray, H_co: FloatArray,
                               H0c: FloatArray) -> FloatArray:
        """R_k of a measurement H_c^o taken from the camera pose H_0^c: ``r_diag``
        (``r_model="constant"``) or the pinhole model at its depth (``"distance"``)."""
        cfg = self.config
        if cfg.r_model == "distance":
            return distance_measurement_covariance(quat, H_co[:3, 3], H0c[:3, :3],
                                                   cfg.pixel_noise, cfg.focal_px,
                                                   cfg.marker_baseline)
        return measurement_covariance(cfg.r_diag, quat)

    def _update(self, entry: Entry, y: FloatArray, H_co: FloatArray,
                H0c: FloatArray) -> Outcome:
        """Gate, then (3.22a-c) with filterpy; modifies ``entry`` in place when accepted."""
        x, P = entry.x, entry.P
        assert x is not None and P is not None
        if float(np.dot(y[:4], x[:4])) < 0.0:  # q and -q are the same rotation
            y[:4] = -y[:4]
        R = self.measurement_covariance(y[:4], H_co, H0c)
        innovation = y - x[:7]
        S = P[:7, :7] + R  # C_k = E_7 (3.19c); [E_7, 0] for the moving model
        d2 = float(innovation @ np.linalg.solve(S, innovation))
        self.last_mahalanobis2 = d2
        moved = float(np.linalg.norm(innovation[4:]))
        turned = 2.0 * math.acos(min(1.0, abs(float(np.dot(y[:4], x[:4])))
                                     / float(np.linalg.norm(x[:4]))))
        self.last_innovation = (moved, turned)
        if not d2 <= self._gate:
            self.counters["measurements_gated_chi2"] += 1
            return Outcome.GATED
        if not math.isinf(self._gate) and (moved > self.config.gate_translation
                                           or turned > self.config.gate_rotation):
            self.counters["measurements_gated_distance"] += 1
            return Outcome.GATED
        kf = self._kf
        kf.x, kf.P = x.copy(), P.copy()
        kf.update(y, HJacobian=self._h_jacobian, Hx=self._h, R=R)
        entry.x, entry.P = kf.x, kf.P
        project_to_tangent(entry.x, entry.P)
        return Outcome.ACCEPTED

    def _reinitialise_after(self, transform_object_to_base: FloatArray) -> bool:
        """Note a rejected measurement (H_0^o); True when the filter should re-start.

        That is when at least ``reinit_support`` of the last
        ``max_consecutive_rejections`` rejections (the newest included) lie within the
        distance gate of the newest one.
        """
        cfg = self.config
        self._rejected.append(transform_object_to_base)
        del self._rejected[:-cfg.max_consecutive_rejections]
        newest = self._rejected[-1]
        support = sum(  # the newest counts itself
            1 for H in self._rejected
            if np.linalg.norm(H[:3, 3] - newest[:3, 3]) <= cfg.gate_translation
            and rotation_angle_between(H[:3, :3], newest[:3, :3]) <= cfg.gate_rotation)
        return support >= cfg.reinit_support

    # ------------------------------------------------------------------ prediction
    def _predict(self, prev: Entry, cur: Entry) -> tuple[FloatArray, FloatArray]:
        """One Euler step (3.22f-g) from ``prev`` to ``cur`` with filterpy's predict.

        The transition (Phi, B) depends only on the input and the step, so it is cached
        on ``cur`` for replays; the noise term depends on the state and is rebuilt.
        """
        if self._moving:
            return self._predict_moving(prev, cur)
        Phi, B, u, dt = cur.step_from(prev, self.config.input_hold)
        x, P = prev.x, prev.P
        assert x is not None and P is not None
        # G_k Q_k G_k^T with Q_k per nominal step, scaled by nominal_dt / dt for other
        # step lengths; G is block diagonal, so the product is built per block.
        G_r = (0.5 * dt) * xi_left(x[:4])
        scale = self.config.nominal_dt / dt
        Q = np.zeros((7, 7))
        Q[:4, :4] = (G_r * (self._q_diag[:3] * scale)) @ G_r.T
        Q[4:, 4:] = np.diag(self._q_diag[3:] * (scale * dt * dt))
        kf = self._kf
        kf.x, kf.P = x, P
        kf.F, kf.B, kf.Q = Phi, B, Q
        kf.predict(u)
        x_new = kf.x
        x_new[:4] /= np.linalg.norm(x_new[:4])
        return x_new, kf.P

    def _predict_moving(self, prev: Entry, cur: Entry) -> tuple[FloatArray, FloatArray]:
        """One Euler step of a moving model (:mod:`~.moving`) with filterpy's predict: x by
        :func:`~.moving.moving_step`, P by F at x_k and ``G Q_k G^T``; u held as above."""
        dt = cur.t - prev.t
        u = 0.5 * (prev.u + cur.u) if self.config.input_hold == "average" else prev.u
        x, P = prev.x, prev.P
        assert x is not None and P is not None
        kf = self._kf
        assert isinstance(kf, MovingEKF)
        kf.x, kf.P, kf.dt = x, P, dt
        kf.F = moving_transition_jacobian(x, u, dt)
        kf.Q = moving_process_noise(x, dt, self._q_moving, self.config.nominal_dt)
        kf.predict(u)
        x_new = kf.x
        x_new[:4] /= np.linalg.norm(x_new[:4])
        return x_new, kf.P

    def _replay(self, i: int) -> None:
        """Re-predict history entries i+1.. from entry i with their stored inputs.

        ``replay="composed"`` (default) and at least ``composed_min_steps`` steps:
        :func:`~.history.compose_replay`, the same recursion in closed form; else one
        :meth:`_predict` per step (always for the constant-velocity model, not linear in x).
        """
        h = self._history
        n = len(h) - 1 - i
        if (self.config.replay == "composed" and n >= self.config.composed_min_steps
                and not self._moving):
            compose_replay(h.entries, i, self.config.nominal_dt, self._q_diag,
                           self.config.input_hold)
            self.counters["replayed_predictions"] += n
            return
        for j in range(i + 1, len(h)):
            h[j].x, h[j].P = self._predict(h[j - 1], h[j])
            h[j].lazy = None
            self.counters["replayed_predictions"] += 1

    # ------------------------------------------------------------------ output
    def estimate(self, now: float | None = None) -> Estimate | None:
        """Output (3.23) at the newest joint state; None before the first measurement.

        A moving model adds the base-frame velocities (and turn rate) with their
        covariance (:func:`~.moving.moving_output_jacobian`).

        ``now`` [s] (default: the newest joint-state stamp) sets the age of the newest
        accepted measurement and with it ``valid``.
        """
        if not self.initialised or self._last_accepted_t is None:
            return None
        entry = self._history[-1]
        x, P = entry.x, entry.P
        assert x is not None and P is not None
        if self._camera_cache is not None and self._camera_cache[0] == entry.t:
            H0c = self._camera_cache[1]
        else:
            H0c = self.robot.fk(entry.q, self.config.camera_frame)
        R0c = H0c[:3, :3]
        R_co = matrix_from_quat(x[:4])
        H_co = homogeneous(R_co, R0c.T @ x[4:7])  # t_c^o = (R_0^c)^T d_c^o
        H_0o = homogeneous(R0c @ R_co, H0c[:3, 3] + x[4:7])  # (3.23)
        J = moving_output_jacobian(x, R0c) if self._moving else output_jacobian(x, R0c)
        cov = J @ P @ J.T
        cov = 0.5 * (cov + cov.T)
        motion = {}
        if self._moving:  # 12x12 over [pose (6), v_o, w_o] (13x13 with omega)
            motion = {"linear_velocity": x[7:10].copy(), "angular_velocity": x[10:13].copy(),
                      "motion_covariance": cov,
                      "turn_rate": float(x[13]) if self.config.turning else None}
            cov = cov[:6, :6].copy()
        now = entry.t if now is None else now
        age = max(0.0, now - self._last_accepted_t)
        return Estimate(stamp=entry.t, transform_object_to_base=H_0o,
                        transform_object_to_camera=H_co, covariance=cov, age=age,
                        measurement_stamp=self._last_accepted_t,
                        valid=(age <= self.config.max_age
                               and self._confirmations >= self.config.min_confirmations),
                        state=x.copy(), **motion)

    def reset(self) -> None:
        """Forget everything (a new episode); counters are kept."""
        self._history.clear()
        self._pending.clear()
        self._last_measurement_t = self._last_accepted_t = None
        self._rejected.clear()
        self._confirmations = 0
        self._camera_cache = None


def _identity_jacobian(_x: FloatArray) -> FloatArray:
    return E7


def _hx(x: FloatArray) -> FloatArray:
    return x


def _vector(v: ArrayLike, name: str, n: int = 7) -> FloatArray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as exc:
        raise EstimatorError(f"{name} is not numeric: {exc}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise EstimatorError(f"{name} must be {n} finite numbers, got shape {a.shape}")
    return a


def _rigid(H: ArrayLike, tol: float = 1e-4) -> FloatArray:
    try:
        H = np.asarray(H, dtype=float)
    except (TypeError, ValueError) as exc:
        raise EstimatorError(f"transform is not numeric: {exc}") from None
    if H.shape != (4, 4) or not np.all(np.isfinite(H)):
        raise EstimatorError(f"transform must be a finite 4x4 matrix, got shape {H.shape}")
    R = H[:3, :3]
    if (np.abs(R.T @ R - E3).max() > tol or np.linalg.det(R) < 0.0
            or np.abs(H[3] - [0.0, 0.0, 0.0, 1.0]).max() > tol):
        raise EstimatorError("transform is not a rigid (rotation + translation) transform")
    return H

