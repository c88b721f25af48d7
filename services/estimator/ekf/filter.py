"""Extended Kalman filter of the object pose relative to the eye-in-hand camera (Sec. 3.2).

The pure core of the estimator service: no bus, no threads. It implements (3.16)-(3.23)
on top of :class:`filterpy.kalman.ExtendedKalmanFilter` (filterpy does the predict and
update algebra; this module supplies the model, the Jacobians and the bookkeeping).

State, input and model (frames: 0 base, c camera (OpenCV axes), o object):

* ``x = [r_c^o (4), d_c^o (3)]``: Hamilton unit quaternion [w, x, y, z] of R_c^o (object
  to camera) and ``d_c^o = d_0^o - d_0^c`` [m] expressed in the BASE frame.
* ``u = [omega_c (3), v_c (3)]`` (3.15): camera angular velocity [rad/s] in the CAMERA
  frame, ``omega_c = (R_0^c)^T J_w(q) qd``, and camera linear velocity [m/s] in the BASE
  frame, ``v_c = J_v(q) qd`` (geometric Jacobian of the camera frame, (2.6)-(2.8)).
* Continuous model, derived here (the printed (3.12)-(3.16) mix conventions). For a
  static object ``R_c^o = (R_0^c)^T R_0^o`` and ``d/dt R_0^c = R_0^c [omega_c]x``, so
  ``d/dt R_c^o = -[omega_c]x R_c^o``, i.e. in Hamilton quaternions (left product)::

      r_dot = -1/2 [0, omega_c] (x) r = -1/2 M(omega_c) r,       d_dot = -v_c      (3.16)

  with ``M(w) r = [0, w] (x) r`` (:func:`models.rotations.omega_matrix_world`). The
  thesis' (3.14) with its Omega (3.13) is the *right* product ``r (x) [0, w]`` and a
  plus sign; that is the rate of the inverse rotation and would turn the wrong way.
* Process noise on the input, ``u_true = u_measured - w`` (3.15).
* Euler discretisation (3.17) with the step ``T_a = t_{k+1} - t_k`` between two joint
  states::

      x_{k+1} = Phi_k x_k + B_k u_k,  Phi_k = blockdiag(E_4 - T_a/2 M(omega), E_3),
                                     B_k u_k = [0; -T_a v]                     (3.19a)

  The model is *linear* in x for a given u, so filterpy's ``x = F x + B u`` is the
  exact Euler step. The noise Jacobian (3.19b, printed with errors) is::

      G_k = dF/dw = T_a * [ 1/2 Xi(r)   0  ]   Xi(r) = [ -r_v^T            ]
                          [ 0           E_3 ]           [ r_0 E_3 - [r_v]x ]

  (``[0, w] (x) r = Xi(r) w``), and ``C_k = E_7`` (3.19c).

Modelling decisions beyond the thesis (each one documented at its place below):

* Input hold: by default the input over ``[t_k, t_{k+1})`` is the mean of the inputs
  measured at both ends (both are known when the joint state k+1 arrives); the thesis'
  zero-order hold ``u_k`` is available with ``input_hold="zoh"``.
* Q_k (Table A.5) is the covariance of w_k per step of the *nominal* sample time
  ``nominal_dt`` (1 ms, the joint-state period). For a step of another length the
  added covariance is scaled by ``nominal_dt / T_a`` (i.e. Q_k * T_a is a spectral
  density), so splitting a step (delayed measurements) does not change the result.
* R_k (Table A.5) has 6 printed entries for a 7-dim output. ``r_diag`` takes either 7
  entries (used as given on [quaternion (4), d (3)]; the default, from
  :data:`models.params.KALMAN`, puts 0.0004 on all 7) or 6 entries ``[rotation vector
  of the measurement error in the object frame (3) [rad^2], d (3) [m^2]]``, which are
  mapped to the quaternion components through ``dq = 1/2 q (x) [0, dtheta]`` plus a
  radial term ``(mean rotation variance / 4) q q^T`` that keeps S invertible.
* Quaternion sign: the measured quaternion is aligned with the state (q.r >= 0) before
  every update; after every update the quaternion is re-normalised and its covariance
  projected onto the tangent space (``P <- N P N^T``, ``N = E - r r^T``).
* Innovation gating, two tests, either one rejects:

  1. Mahalanobis distance ``y^T S^-1 y`` against the chi-square quantile
     ``gate_probability`` with ``gate_dof = 6`` degrees of freedom (the pose has 6;
     the radial quaternion component of y is zero to second order).
  2. A distance gate in metres and radians: ``|d_meas - d_pred| > gate_translation``
     or the angle between the measured and predicted rotation ``> gate_rotation``.
     Table A.5's Q (10 (m/s)^2 per 1 ms step on the camera velocity) lets P grow by
     ~1e-3 m^2 between two 10 Hz images, so S ~ 1.7e-3 m^2 and the chi-square gate
     passes a 5 cm jump (squared distance ~1.5) and a 10 cm one (~5); the update
     gain is ~0.77, so a 5 cm false detection pulled the estimate by ~4 cm. The
     distance gate does not depend on the tuning: a static object does not jump.

  ``gate_probability = 1`` turns both tests off (no gating at all).
  Rejected measurements are counted (``measurements_gated``, split into
  ``measurements_gated_chi2`` and ``measurements_gated_distance``).
  Rejected measurements in a row re-initialise the filter from the newest one (the
  object was moved, or the filter had locked onto a wrong first measurement) when at
  least ``reinit_support`` of the last ``max_consecutive_rejections`` agree with the
  newest, within the distance gate in the base frame (a moved object is seen
  consistently; false detections scatter in random directions and never re-initialise
  the filter, however many arrive in a row, but the good measurements between them
  do). With ``min_confirmations`` > 1 an estimate is valid only after that many
  accepted measurements since the (re-)initialisation, so a false first measurement
  alone never gives a valid estimate.
* Time alignment: every joint state appends a history entry (stamp, q, qd, u, x, P).
  A measurement stamped ``t_m`` (exposure time) restores the entry at or before
  ``t_m``, predicts to ``t_m``, is applied there with the camera pose at ``t_m``
  (``q`` interpolated linearly between joint states) and the later inputs are
  replayed up to now. The replay is done in closed form (``replay="composed"``,
  :meth:`ObjectPoseFilter._replay_composed`): f is linear in x for a given input, so the
  n stored 1 ms steps compose into products of the A_k blocks (a prefix scan) and
  prefix sums of the propagated process noise, with the state-dependent G_k evaluated
  on the *new* trajectory; the result equals the step-by-step replay to rounding
  (1e-15 relative measured, 1e-12 tested) at ~1/5 of its cost (0.4-0.6 ms instead of
  2-3.6 ms for a 100-150 ms delay; bench/estimator.py). Entries in between are only
  filled in when a later measurement needs one. Measurements older than
  ``history_horizon`` or than the last applied measurement are stale; measurements
  newer than the newest joint state are deferred until the joint states catch up.
* Output (3.23) with the camera pose of the newest joint state; its 6x6 covariance over
  [position in base (3), rotation vector in base (3)] is ``J P J^T`` with the output
  map Jacobian ``J`` (:func:`output_jacobian`). The estimate is valid once initialised
  and while the newest accepted measurement is at most ``max_age`` old.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from models.params import KALMAN
from models.robot import Robot
from models.rotations import homogeneous, matrix_from_quat, omega_matrix_world

__all__ = [
    "Estimate",
    "EstimatorError",
    "FilterConfig",
    "ObjectPoseFilter",
    "Outcome",
    "measurement_covariance",
    "noise_jacobian",
    "output_jacobian",
    "state_rate",
    "transition",
]

FloatArray = NDArray[np.float64]

_E3 = np.eye(3)
_E7 = np.eye(7)


class EstimatorError(Exception):
    """Base of every error raised by the estimator package (bad config or input)."""


# --------------------------------------------------------------------------------------
# Model functions (3.16)-(3.19), pure and testable on their own
# --------------------------------------------------------------------------------------
def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


# Constant bases of the maps that are linear in their argument (faster than building
# the matrices element by element): M(w) = w . _M_BASIS, Xi(r) = r . _XI_LEFT_BASIS.
_M_BASIS = np.stack([omega_matrix_world(e) for e in _E3]).reshape(3, 16)
_XI_LEFT_BASIS = np.stack([np.vstack((-e[1:][None, :], e[0] * _E3 - _skew(e[1:])))
                           for e in np.eye(4)]).reshape(4, 12)
_XI_RIGHT_BASIS = np.stack([np.vstack((-e[1:][None, :], e[0] * _E3 + _skew(e[1:])))
                            for e in np.eye(4)]).reshape(4, 12)


def _xi_left(r: FloatArray) -> FloatArray:
    """4x3 Xi(r) with ``[0, w] (x) r = Xi(r) w`` (left product)."""
    return (r @ _XI_LEFT_BASIS).reshape(4, 3)


def _xi_right(r: FloatArray) -> FloatArray:
    """4x3 with ``r (x) [0, w] = Xi_R(r) w`` (right product)."""
    return (r @ _XI_RIGHT_BASIS).reshape(4, 3)


def state_rate(x: ArrayLike, u: ArrayLike) -> FloatArray:
    """Continuous model f(x, u, 0) (3.16a), derived: [-1/2 [0, omega_c] (x) r; -v_c].

    ``x = [r_c^o (4), d_c^o (3) [m, base]]``, ``u = [omega_c (3) [rad/s, camera],
    v_c (3) [m/s, base]]``.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    return np.concatenate((-0.5 * omega_matrix_world(u[:3]) @ x[:4], -u[3:]))


def transition(u: ArrayLike, dt: float) -> tuple[FloatArray, FloatArray]:
    """Euler step (3.17a) as ``x_{k+1} = Phi x_k + B u``: returns (Phi (7x7), B (7x6)).

    Phi is (3.19a) with the derived sign, ``E_4 - dt/2 M(omega_c)``; B maps v_c to
    ``-dt v_c``. Exact for the Euler step because f is linear in x.
    """
    u = np.asarray(u, dtype=float)
    Phi = _E7.copy()
    Phi[:4, :4] -= (0.5 * dt) * (u[:3] @ _M_BASIS).reshape(4, 4)
    B = np.zeros((7, 6))
    B[4:, 3:] = -dt * _E3
    return Phi, B


def noise_jacobian(x: ArrayLike, dt: float) -> FloatArray:
    """G_k = dF/dw (3.19b), corrected: ``dt * blockdiag(1/2 Xi(r), E_3)`` (7x6)."""
    x = np.asarray(x, dtype=float)
    G = np.zeros((7, 6))
    G[:4, :3] = (0.5 * dt) * _xi_left(x[:4])
    G[4:, 3:] = dt * _E3
    return G


def measurement_covariance(r_diag: ArrayLike, quat: ArrayLike) -> FloatArray:
    """R_k (3.21a) on the 7-dim output [quaternion (4), d (3)].

    7 entries: ``diag(r_diag)``. 6 entries ``[rotation (3) [rad^2], position (3) [m^2]]``:
    the rotation part, a small rotation vector dtheta of the error in the object frame
    (``q_meas = q (x) exp(dtheta / 2)``), is mapped by ``dq = 1/2 Xi_R(q) dtheta``; a
    radial variance ``mean(rotation) / 4`` along ``q`` keeps the matrix invertible
    (for isotropic rotation noise s^2 the quaternion block is exactly ``s^2/4 E_4``).
    """
    r = np.asarray(r_diag, dtype=float)
    if r.shape == (7,):
        return np.diag(r)
    q = np.asarray(quat, dtype=float)
    Xi = _xi_right(q)
    R = np.zeros((7, 7))
    R[:4, :4] = 0.25 * Xi @ np.diag(r[:3]) @ Xi.T + 0.25 * float(np.mean(r[:3])) * np.outer(q, q)
    R[4:, 4:] = np.diag(r[3:])
    return R


def output_jacobian(x: ArrayLike, rotation_camera_to_base: ArrayLike) -> FloatArray:
    """6x7 Jacobian of the output error [d_0^o (3), rotation vector in base (3)] w.r.t. x.

    Position: ``d_0^o = d_0^c + d_c^o`` (3.23), so ``d d_0^o / d d_c^o = E_3``. Rotation:
    a state error dq is the left perturbation ``dphi_c = 2 vec(dq (x) r*)`` in the camera
    frame, and ``R_0^o = R_0^c R_c^o`` rotates it to base: ``dphi_0 = R_0^c dphi_c``.
    """
    r = np.asarray(x, dtype=float)[:4]
    R0c = np.asarray(rotation_camera_to_base, dtype=float)
    J = np.zeros((6, 7))
    J[:3, 4:] = _E3
    # vec(a (x) r*) = [-r_v, r_0 E_3 + [r_v]x] a
    J[3:, :4] = 2.0 * R0c @ np.hstack((-r[1:][:, None], r[0] * _E3 + _skew(r[1:])))
    return J


# --------------------------------------------------------------------------------------
# Configuration and results
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FilterConfig:
    """Tuning and bookkeeping of :class:`ObjectPoseFilter` (defaults: Table A.5)."""

    #: R_k: 7 entries [quat (4) [-], d (3) [m^2]] or 6 [rotvec (3) [rad^2], d (3) [m^2]].
    r_diag: tuple[float, ...] = KALMAN.r_diag
    #: Q_k: [w_omega (3) [(rad/s)^2], w_v (3) [(m/s)^2]] per step of ``nominal_dt``.
    q_diag: tuple[float, ...] = KALMAN.q_diag
    nominal_dt: float = 1e-3  # [s] T_a at which q_diag is the per-step covariance
    #: P_0: "identity" (thesis, E_7) or "measurement" (R_k of the first measurement).
    initial_covariance: Literal["identity", "measurement"] = "identity"
    input_hold: Literal["average", "zoh"] = "average"
    gate_probability: float = 0.999  # chi-square quantile of the innovation gate
    gate_dof: int = 6
    #: distance gate on the innovation: position [m] and rotation angle [rad]
    #: (math.inf: off); see the module docstring
    gate_translation: float = 0.03
    gate_rotation: float = math.radians(10.0)
    #: then re-initialise from the newest measurement, if the rejected ones agree
    max_consecutive_rejections: int = 5
    #: re-initialise when the newest rejected pose agrees (within the distance gate)
    #: with at least ``reinit_support - 1`` of the last ``max_consecutive_rejections``
    #: rejected ones: good measurements interleaved with false ones still re-start a
    #: filter that locked onto a false first measurement
    reinit_support: int = 3
    #: the estimate is valid only after this many accepted measurements since the last
    #: (re-)initialisation (1: as the thesis, valid from the first measurement); a
    #: single false detection then never yields a valid estimate
    min_confirmations: int = 1
    max_age: float = 1.0  # [s] newest accepted measurement older than this: invalid
    history_horizon: float = 0.5  # [s] oldest measurement delay that can be applied
    max_pending: int = 8  # measurements waiting for joint states to catch up
    #: replay of the inputs after a delayed measurement: "composed" (closed form,
    #: vectorised, exact; :meth:`ObjectPoseFilter._replay_composed`) or "sequential"
    #: (one filterpy predict per stored step)
    replay: Literal["composed", "sequential"] = "composed"
    composed_min_steps: int = 8  # shorter replays run step by step (cheaper there)
    camera_frame: str = "camera"

    def __post_init__(self) -> None:
        if len(self.r_diag) not in (6, 7) or not all(v > 0 and math.isfinite(v)
                                                     for v in self.r_diag):
            raise EstimatorError(f"r_diag needs 6 or 7 positive entries, got {self.r_diag}")
        if len(self.q_diag) != 6 or not all(v >= 0 and math.isfinite(v) for v in self.q_diag):
            raise EstimatorError(f"q_diag needs 6 non-negative entries, got {self.q_diag}")
        if self.initial_covariance not in ("identity", "measurement"):
            raise EstimatorError("initial_covariance must be 'identity' or 'measurement', "
                                 f"got {self.initial_covariance!r}")
        if self.input_hold not in ("average", "zoh"):
            raise EstimatorError(f"input_hold must be 'average' or 'zoh', got {self.input_hold!r}")
        if not 0.0 < self.gate_probability <= 1.0:
            raise EstimatorError(f"gate_probability must be in (0, 1], got {self.gate_probability}")
        if self.gate_dof < 1:
            raise EstimatorError(f"gate_dof must be >= 1, got {self.gate_dof}")
        for name in ("nominal_dt", "max_age", "history_horizon", "gate_translation",
                     "gate_rotation"):
            if not getattr(self, name) > 0:
                raise EstimatorError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.replay not in ("composed", "sequential"):
            raise EstimatorError(f"replay must be 'composed' or 'sequential', got {self.replay!r}")
        if self.max_consecutive_rejections < 1 or self.max_pending < 0:
            raise EstimatorError("max_consecutive_rejections >= 1 and max_pending >= 0 required")
        if not 1 <= self.reinit_support <= self.max_consecutive_rejections:
            raise EstimatorError("reinit_support must be in [1, max_consecutive_rejections], "
                                 f"got {self.reinit_support}")
        if self.min_confirmations < 1:
            raise EstimatorError(f"min_confirmations must be >= 1, got {self.min_confirmations}")

    @property
    def gate_threshold(self) -> float:
        """Squared Mahalanobis distance above which a measurement is rejected."""
        if self.gate_probability >= 1.0:
            return math.inf
        return float(chi2.ppf(self.gate_probability, self.gate_dof))


class Outcome(StrEnum):
    """What :meth:`ObjectPoseFilter.on_measurement` did with a measurement."""

    INITIALISED = "initialised"  # first measurement: x_0 = y, P_0
    ACCEPTED = "accepted"  # measurement update applied at its stamp
    REINITIALISED = "reinitialised"  # too many rejections in a row: x_0 = y again
    GATED = "gated"  # rejected by an innovation gate (chi-square or distance)
    STALE = "stale"  # older than the history or than the last applied measurement
    DEFERRED = "deferred"  # newer than the newest joint state: applied later

    @property
    def accepted(self) -> bool:
        """True when the measurement went into the state."""
        return self in (Outcome.INITIALISED, Outcome.ACCEPTED, Outcome.REINITIALISED)


@dataclass(frozen=True)
class Estimate:
    """The filter output (3.23) at ``stamp`` (the newest joint state) [s]."""

    stamp: float  # [s] time of the pose
    transform_object_to_base: FloatArray  # 4x4 H_0^o
    transform_object_to_camera: FloatArray  # 4x4 H_c^o
    covariance: FloatArray  # 6x6 over [position in base [m], rotation vector in base [rad]]
    age: float  # [s] now minus the stamp of the newest accepted measurement
    valid: bool  # initialised and age <= max_age
    state: FloatArray  # 7 [r_c^o, d_c^o]
    state_covariance: FloatArray  # 7x7


@dataclass
class _Entry:
    """One point of the history: the filter state right after the joint state at t."""

    t: float  # [s]
    q: FloatArray  # [rad]
    qd: FloatArray  # [rad/s]
    u: FloatArray  # [omega_c (camera), v_c (base)] at t
    x: FloatArray | None  # state (None: not initialised yet)
    P: FloatArray | None
    #: cached (Phi, B, held input, dt) of the step from the previous entry to this one
    step: tuple[FloatArray, FloatArray, FloatArray, float] | None = None
    #: the same step for the composed replay: [A (16, row-major), held v_c (3), dt]
    packed: FloatArray | None = None
    #: (segment, index) when a composed replay left x, P to be filled in on demand;
    #: x and P are then out of date (``ObjectPoseFilter._materialise``)
    lazy: tuple[_Segment, int] | None = None


@dataclass
class _Segment:
    """The closed-form replay of ``ObjectPoseFilter._replay_composed`` from one entry.

    Step k (0-based) after the start entry: ``C[k]`` = A_k ... A_0, ``U[k]`` = sum of
    C_j^-1 Q_rr,j C_j^-T, ``r[k]`` the unit quaternion, ``d[k]`` the position,
    ``P_dd[k]`` the summed position noise; ``P0`` the covariance at the start entry.
    """

    C: FloatArray
    U: FloatArray
    r: FloatArray
    d: FloatArray
    P_dd: FloatArray
    P0: FloatArray

    def state(self, k: int) -> tuple[FloatArray, FloatArray]:
        """(x, P) after step k."""
        C = self.C[k]
        P = np.empty((7, 7))
        P[:4, :4] = C @ (self.P0[:4, :4] + self.U[k]) @ C.T
        P[:4, 4:] = C @ self.P0[:4, 4:]
        P[4:, :4] = P[:4, 4:].T
        P[4:, 4:] = self.P0[4:, 4:] + np.diag(self.P_dd[k])
        return np.concatenate((self.r[k], self.d[k])), P


@dataclass
class _Pending:
    t: float
    transform_object_to_camera: FloatArray


def _counters() -> dict[str, int]:
    return {k: 0 for k in ("joint_states", "joint_states_stale", "predictions",
                           "replayed_predictions", "measurements_accepted",
                           "measurements_gated", "measurements_gated_chi2",
                           "measurements_gated_distance", "measurements_stale",
                           "measurements_deferred",
                           "initialisations", "reinitialisations")}


# --------------------------------------------------------------------------------------
# The filter
# --------------------------------------------------------------------------------------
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
        self._kf = ExtendedKalmanFilter(dim_x=7, dim_z=7, dim_u=6)
        self._q_diag = np.asarray(self.config.q_diag, dtype=float)
        self._gate = self.config.gate_threshold
        self._history: list[_Entry] = []
        self._stamps: list[float] = []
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
        return self._stamps[-1] if self._stamps else None

    # ------------------------------------------------------------------ inputs
    def camera_input(self, q: ArrayLike, qd: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """u (3.15) from the model Jacobian: ([omega_c (camera), v_c (base)], H_0^c)."""
        H0c = self.robot.fk(q, self.config.camera_frame)
        twist = self.robot.jacobian(q, self.config.camera_frame) @ np.asarray(qd, float)
        return np.concatenate((H0c[:3, :3].T @ twist[3:], twist[:3])), H0c

    def on_joint_state(self, stamp: float, q: ArrayLike, qd: ArrayLike) -> None:
        """Predict the state to ``stamp`` [s] with the joint state (q [rad], qd [rad/s]).

        A stamp not newer than the previous one is counted as stale and ignored.
        Raises :class:`EstimatorError` for non-finite or wrongly shaped input.
        """
        q = _vector(q, "q")
        qd = _vector(qd, "qd")
        if not math.isfinite(stamp):
            raise EstimatorError(f"stamp must be finite, got {stamp}")
        if self._stamps and stamp <= self._stamps[-1]:
            self.counters["joint_states_stale"] += 1
            return
        u, H0c = self.camera_input(q, qd)
        self.counters["joint_states"] += 1
        entry = _Entry(stamp, q, qd, u, None, None)
        if self._history:
            prev = self._history[-1]
            if prev.x is not None:
                entry.x, entry.P = self._predict(prev, entry)
                self.counters["predictions"] += 1
        self._history.append(entry)
        self._stamps.append(stamp)
        self._camera_cache = (stamp, H0c)
        self._trim()
        if self._pending and self._pending[0].t <= stamp:
            ready = [p for p in self._pending if p.t <= stamp]
            self._pending = [p for p in self._pending if p.t > stamp]
            for p in ready:
                self._apply(p.t, p.transform_object_to_camera)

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
        if not self._stamps or self._stale(stamp):
            self.counters["measurements_stale"] += 1
            return Outcome.STALE
        if stamp > self._stamps[-1]:
            if len(self._pending) >= self.config.max_pending:
                self.counters["measurements_stale"] += 1
                return Outcome.STALE
            self._pending.append(_Pending(stamp, H))
            self._pending.sort(key=lambda p: p.t)
            self.counters["measurements_deferred"] += 1
            return Outcome.DEFERRED
        return self._apply(stamp, H)

    def _stale(self, stamp: float) -> bool:
        if stamp < self._stamps[0] or stamp < self._stamps[-1] - self.config.history_horizon:
            return True
        return self._last_measurement_t is not None and stamp < self._last_measurement_t

    def _apply(self, stamp: float, H_co: FloatArray) -> Outcome:
        """Restore the state at ``stamp``, update (3.22a-c) or initialise, replay to now."""
        if self._stale(stamp):
            self.counters["measurements_stale"] += 1
            return Outcome.STALE
        i = bisect.bisect_right(self._stamps, stamp) - 1
        base = self._history[i]
        self._materialise(base)
        # the joint state at the stamp: q interpolated, u interpolated (or held)
        if stamp > base.t:
            nxt = self._history[i + 1]
            a = (stamp - base.t) / (nxt.t - base.t)
            q_m = (1.0 - a) * base.q + a * nxt.q
            qd_m = (1.0 - a) * base.qd + a * nxt.qd
            u_m, H0c = self.camera_input(q_m, qd_m)
            if self.config.input_hold == "zoh":
                u_m = base.u
            entry = _Entry(stamp, q_m, qd_m, u_m, None, None)
            if base.x is not None:
                entry.x, entry.P = self._predict(base, entry)
                self.counters["replayed_predictions"] += 1
            nxt.step = nxt.packed = None  # its predecessor changes
            self._history.insert(i + 1, entry)
            self._stamps.insert(i + 1, stamp)
            i += 1
        else:
            entry = base
            H0c = self.robot.fk(entry.q, self.config.camera_frame)
        y = np.concatenate((_quat_of_rotation(H_co[:3, :3]), H0c[:3, :3] @ H_co[:3, 3]))
        self._last_measurement_t = stamp
        if entry.x is None:
            outcome = Outcome.INITIALISED
            self.counters["initialisations"] += 1
        else:
            outcome = self._update(entry, y)
            if outcome is Outcome.GATED:
                self.counters["measurements_gated"] += 1
                if not self._reinitialise_after(H0c @ H_co):
                    return outcome
                outcome = Outcome.REINITIALISED
                self.counters["reinitialisations"] += 1
        if outcome is not Outcome.ACCEPTED:  # (re-)initialise: x_0 = y_k, P_0
            entry.x = y.copy()
            entry.P = (_E7.copy() if self.config.initial_covariance == "identity"
                       else measurement_covariance(self.config.r_diag, y[:4]))
            _project(entry.x, entry.P)
        self._rejected.clear()
        self._last_accepted_t = stamp
        self._confirmations = 1 if outcome is not Outcome.ACCEPTED else self._confirmations + 1
        self.counters["measurements_accepted"] += 1
        self._replay(i)
        return outcome

    def _update(self, entry: _Entry, y: FloatArray) -> Outcome:
        """Gate, then (3.22a-c) with filterpy; modifies ``entry`` in place when accepted."""
        x, P = entry.x, entry.P
        assert x is not None and P is not None
        if float(np.dot(y[:4], x[:4])) < 0.0:  # q and -q are the same rotation
            y[:4] = -y[:4]
        R = measurement_covariance(self.config.r_diag, y[:4])
        innovation = y - x
        S = P + R  # C_k = E_7 (3.19c)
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
        kf.update(y, HJacobian=_identity_jacobian, Hx=_hx, R=R)
        entry.x, entry.P = kf.x, kf.P
        _project(entry.x, entry.P)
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
        support = sum(
            1 for H in self._rejected
            if np.linalg.norm(H[:3, 3] - newest[:3, 3]) <= cfg.gate_translation
            and _angle(H[:3, :3], newest[:3, :3]) <= cfg.gate_rotation)  # incl. newest
        return support >= cfg.reinit_support

    # ------------------------------------------------------------------ prediction
    def _predict(self, prev: _Entry, cur: _Entry) -> tuple[FloatArray, FloatArray]:
        """One Euler step (3.22f-g) from ``prev`` to ``cur`` with filterpy's predict.

        The transition (Phi, B) depends only on the input and the step, so it is cached
        on ``cur`` for replays; the noise term depends on the state and is rebuilt.
        """
        if cur.step is None:
            dt = cur.t - prev.t
            u = 0.5 * (prev.u + cur.u) if self.config.input_hold == "average" else prev.u
            Phi, B = transition(u, dt)
            cur.step = (Phi, B, u, dt)
            cur.packed = np.concatenate((Phi[:4, :4].ravel(), u[3:], (dt,)))
        Phi, B, u, dt = cur.step
        x, P = prev.x, prev.P
        assert x is not None and P is not None
        # G_k Q_k G_k^T with Q_k per nominal step, scaled by nominal_dt / dt for other
        # step lengths; G is block diagonal, so the product is built per block.
        G_r = (0.5 * dt) * _xi_left(x[:4])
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

    def _replay(self, i: int) -> None:
        """Re-predict history entries i+1.. from entry i with their stored inputs.

        ``replay="composed"`` (default) and at least ``composed_min_steps`` steps:
        :meth:`_replay_composed`, the same recursion in closed form; else one
        :meth:`_predict` per step.
        """
        h = self._history
        n = len(h) - 1 - i
        if self.config.replay == "composed" and n >= self.config.composed_min_steps:
            self._replay_composed(i)
            self.counters["replayed_predictions"] += n
            return
        for j in range(i + 1, len(h)):
            h[j].x, h[j].P = self._predict(h[j - 1], h[j])
            h[j].lazy = None
            self.counters["replayed_predictions"] += 1

    def _replay_composed(self, i: int) -> None:
        """The replay of :meth:`_replay` from entry i, all steps at once (exact).

        Per step j (3.22f-g): ``r_j = A_j r_{j-1} / |.|`` with ``A_j = E_4 - T_a/2
        M(omega_j)``, ``d_j = d_{j-1} - T_a v_j``, ``P_j = Phi_j P_{j-1} Phi_j^T + Q_j``,
        ``Q_j = G_j Q G_j^T`` with G_j (3.19b) taken at r_{j-1}. With the products
        ``C_k = A_k ... A_{i+1}`` (a parallel prefix scan: log2(n) batched 4x4 products)
        this is, exactly::

            r_k = C_k r_i / |C_k r_i|            (f is linear in r; the norm only scales)
            d_k = d_i + sum_{j<=k} (-T_a v_j)
            P_rr,k = C_k (P_rr,i + sum_{j<=k} C_j^-1 Q_rr,j C_j^-T) C_k^T
            P_rd,k = C_k P_rd,i,   P_dd,k = P_dd,i + sum_{j<=k} Q_dd,j

        (``Phi_j = blockdiag(A_j, E_3)`` and G_j is block diagonal, so the blocks
        separate; ``C_k C_j^-1 = A_k ... A_{j+1}``). Q_rr,j needs r_{j-1}, which the
        first line gives for all j at once, so nothing is approximated: the results
        equal the step-by-step replay to rounding (tests/test_ekf.py checks < 1e-12
        relative on states and covariances over 150 steps).
        """
        h = self._history
        cur = h[i]
        assert cur.x is not None and cur.P is not None
        packed = []
        for j in range(i + 1, len(h)):
            e = h[j]
            if e.packed is None:
                if e.step is None:
                    dt_j = e.t - h[j - 1].t
                    u = 0.5 * (h[j - 1].u + e.u) if self.config.input_hold == "average" \
                        else h[j - 1].u
                    Phi, B = transition(u, dt_j)
                    e.step = (Phi, B, u, dt_j)
                Phi, _, u, dt_j = e.step
                e.packed = np.concatenate((Phi[:4, :4].ravel(), u[3:], (dt_j,)))
            packed.append(e.packed)
        n = len(packed)
        steps = np.array(packed)  # (n, 20): A_j (16), held v_c (3), T_a
        A = steps[:, :16].reshape(n, 4, 4)
        v = steps[:, 16:19]
        dt = steps[:, 19]
        # inclusive prefix products C[k] = A[k] ... A[0] (Hillis-Steele scan)
        C = A.copy()
        shift = 1
        while shift < n:
            C[shift:] = C[shift:] @ C[:-shift]
            shift *= 2
        r = C @ cur.x[:4]  # (n, 4)
        r /= np.linalg.norm(r, axis=1)[:, None]
        r_prev = np.vstack((cur.x[:4][None, :], r[:-1]))
        scale = self.config.nominal_dt / dt
        G = (0.5 * dt)[:, None, None] * (r_prev @ _XI_LEFT_BASIS).reshape(n, 4, 3)
        G_T = G.transpose(0, 2, 1)
        Q_rr = (G * (self._q_diag[:3][None, :] * scale[:, None])[:, None, :]) @ G_T
        # A_j^T A_j = (1 + T_a^2 |omega|^2 / 4) E_4 (M(omega) is skew with M^2 =
        # -|omega|^2 E_4), so C_k^-1 = C_k^T / c_k with c_k the squared column norm
        C_T = C.transpose(0, 2, 1)
        C_inv = C_T / np.einsum("nij,nij->n", C[:, :, :1], C[:, :, :1])[:, None, None]
        U = np.cumsum(C_inv @ Q_rr @ C_inv.transpose(0, 2, 1), axis=0)
        P_dd = np.cumsum(self._q_diag[3:][None, :] * (scale * dt * dt)[:, None], axis=0)
        d = cur.x[4:] + np.cumsum(-dt[:, None] * v, axis=0)
        seg = _Segment(C, U, r, d, P_dd, cur.P.copy())
        # the entries in between are filled in only when a later measurement needs one
        # (``_materialise``); the newest is needed at once (estimate, next prediction)
        for k, e in enumerate(h[i + 1:-1]):
            e.lazy = (seg, k)
        last = h[-1]
        last.x, last.P = seg.state(n - 1)
        last.lazy = None

    @staticmethod
    def _materialise(e: _Entry) -> None:
        """Fill in the state of an entry left behind by a composed replay."""
        if e.lazy is not None:
            seg, k = e.lazy
            e.x, e.P = seg.state(k)
            e.lazy = None

    def _trim(self) -> None:
        """Forget history older than the horizon (amortised: in batches)."""
        limit = self._stamps[-1] - self.config.history_horizon
        if len(self._stamps) > 64 and self._stamps[32] < limit:
            k = bisect.bisect_left(self._stamps, limit) - 1
            if k > 0:
                del self._history[:k]
                del self._stamps[:k]

    # ------------------------------------------------------------------ output
    def estimate(self, now: float | None = None) -> Estimate | None:
        """Output (3.23) at the newest joint state; None before the first measurement.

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
        H_co = homogeneous(R_co, R0c.T @ x[4:])  # t_c^o = (R_0^c)^T d_c^o
        H_0o = homogeneous(R0c @ R_co, H0c[:3, 3] + x[4:])  # (3.23)
        J = output_jacobian(x, R0c)
        cov = J @ P @ J.T
        cov = 0.5 * (cov + cov.T)
        now = entry.t if now is None else now
        age = max(0.0, now - self._last_accepted_t)
        return Estimate(stamp=entry.t, transform_object_to_base=H_0o,
                        transform_object_to_camera=H_co, covariance=cov, age=age,
                        valid=(age <= self.config.max_age
                               and self._confirmations >= self.config.min_confirmations),
                        state=x.copy(),
                        state_covariance=P.copy())

    def reset(self) -> None:
        """Forget everything (a new episode); counters are kept."""
        self._history.clear()
        self._stamps.clear()
        self._pending.clear()
        self._last_measurement_t = self._last_accepted_t = None
        self._rejected.clear()
        self._confirmations = 0
        self._camera_cache = None


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------
def _identity_jacobian(_x: FloatArray) -> FloatArray:
    return _E7


def _hx(x: FloatArray) -> FloatArray:
    return x


def _project(x: FloatArray, P: FloatArray) -> None:
    """Re-normalise the quaternion and project its covariance on the tangent space."""
    x[:4] /= np.linalg.norm(x[:4])
    r = x[:4]
    N = np.eye(4) - np.outer(r, r)
    P[:4, :] = N @ P[:4, :]
    P[:, :4] = P[:, :4] @ N
    P[:] = 0.5 * (P + P.T)


def _angle(R_a: FloatArray, R_b: FloatArray) -> float:
    """Angle [rad] of the rotation between two rotation matrices."""
    c = 0.5 * (float(np.trace(R_a.T @ R_b)) - 1.0)
    return math.acos(max(-1.0, min(1.0, c)))


def _quat_of_rotation(R: FloatArray) -> FloatArray:
    """Unit quaternion [w, x, y, z] of one rotation matrix (3.10a), Shepperd's method.

    A scalar fast path of :func:`models.rotations.quat_from_matrix` (that one
    broadcasts and costs ~0.1 ms per call); the sign is fixed later by the alignment.
    """
    (r11, r12, r13), (r21, r22, r23), (r31, r32, r33) = R.tolist()
    trace = r11 + r22 + r33
    k = max(range(4), key=(trace, r11, r22, r33).__getitem__)
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + trace, 0.0))
        q = (0.25 * s, (r32 - r23) / s, (r13 - r31) / s, (r21 - r12) / s)
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r22 - r33, 0.0))
        q = ((r32 - r23) / s, 0.25 * s, (r12 + r21) / s, (r13 + r31) / s)
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 - r11 + r22 - r33, 0.0))
        q = ((r13 - r31) / s, (r12 + r21) / s, 0.25 * s, (r23 + r32) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 - r11 - r22 + r33, 0.0))
        q = ((r21 - r12) / s, (r13 + r31) / s, (r23 + r32) / s, 0.25 * s)
    out = np.array(q)
    return out / np.linalg.norm(out)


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
    if (np.abs(R.T @ R - _E3).max() > tol or np.linalg.det(R) < 0.0
            or np.abs(H[3] - [0.0, 0.0, 0.0, 1.0]).max() > tol):
        raise EstimatorError("transform is not a rigid (rotation + translation) transform")
    return H

