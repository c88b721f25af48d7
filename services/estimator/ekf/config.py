"""Tuning and bookkeeping settings of the object-pose EKF (defaults: Table A.5)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.stats import chi2

from models.params import CAMERA, KALMAN
from services.estimator.errors import EstimatorError

__all__ = ["MOVING_Q_DIAG", "THESIS_FILTER_DT", "FilterConfig", "q_diag_for_step"]

#: [s] the step of the thesis' filter: it ran in the TwinCAT task of 125 us (Sec. 6.1),
#: so Table A.5's Q_k is the covariance of w per 125 us step
THESIS_FILTER_DT = 125e-6


def q_diag_for_step(q_diag: tuple[float, ...], from_dt: float,
                    to_dt: float) -> tuple[float, ...]:
    """Q_k per step of ``from_dt`` [s] as Q_k per step of ``to_dt``, for the same noise.

    w is a white velocity noise: over a step T it moves the pose by ``T w`` (G_k =
    T * ..., (3.19b)), so the pose variance added per step is ``T^2 Q_k(T)``. A random
    walk's variance grows linearly with time, ``T^2 Q_k(T) = S T`` with a fixed spectral
    density S: ``Q_k(T) = S / T``, hence ``Q_k(to) = Q_k(from) * from_dt / to_dt``.
    Table A.5 at 125 us is ``q_diag_for_step(KALMAN.q_diag, THESIS_FILTER_DT, 1e-3)`` =
    Q_k / 8 per 1 ms step; ``FilterConfig(nominal_dt=THESIS_FILTER_DT)`` is the same."""
    return tuple(float(q) * from_dt / to_dt for q in q_diag)


#: Q_k of the pose under the constant-velocity model when none is given (the estimator's
#: CLI, ``--motion-model constant_velocity``). CHOSEN: Table A.5's Q lets the pose
#: random-walk at ~0.1 m/sqrt(s), which the filter cannot tell from a velocity (18 mm/s
#: off after 2 s at 5 cm/s, 10 Hz); with the twist in the state, the pose keeps only a
#: small walk and the velocity is within ~1 mm/s (docs/estimator.md)
MOVING_Q_DIAG = (1e-6,) * 6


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
    #: (math.inf: off); see docs/estimator.md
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
    #: vectorised, exact; :func:`~.history.compose_replay`) or "sequential"
    #: (one filterpy predict per stored step)
    replay: Literal["composed", "sequential"] = "composed"
    composed_min_steps: int = 8  # shorter replays run step by step (cheaper there)
    camera_frame: str = "camera"
    #: R_k: "constant" (``r_diag`` for every measurement) or "distance" (the pinhole
    #: model of :func:`~.model.distance_measurement_covariance`: the position variance
    #: grows with z^2 across and z^4 along the optical axis; ``r_diag`` is then unused)
    r_model: Literal["constant", "distance"] = "constant"
    pixel_noise: float = 0.5  # [px] std of an image corner (r_model="distance")
    focal_px: float = CAMERA.fx  # [px] focal length (Table A.4, full resolution)
    #: [m] extent of the marker pattern: the spread of the marker centres of
    #: models.grasp_object (0.14 m in x_o and in z_o)
    marker_baseline: float = 0.14
    #: process model (issue 17): "still" (the thesis' static object, state 7),
    #: "constant_velocity" (the object's twist in the state, 13; :mod:`.moving`) or
    #: "constant_turn" (and the turn rate of its velocity about the base z, 14)
    motion_model: Literal["still", "constant_velocity", "constant_turn"] = "still"
    #: constant_velocity: covariance of the white acceleration noise of v_o
    #: [(m/s^2)^2] and of w_o [(rad/s^2)^2] per step of ``nominal_dt``, scaled with the
    #: step like ``q_diag`` (spectral density ``q * nominal_dt``); docs/estimator.md
    q_linear_acceleration: float = 1e-2
    q_angular_acceleration: float = 1e-2
    #: constant_velocity: P_0 of v_o [(m/s)^2] and w_o [(rad/s)^2] at a (re-)
    #: initialisation, where both are set to 0 (0.1 m/s and 0.3 rad/s standard deviation)
    initial_linear_velocity_variance: float = 0.1**2
    initial_angular_velocity_variance: float = 0.3**2
    #: constant_turn: white acceleration noise of the turn rate [(rad/s^2)^2] per step
    #: of ``nominal_dt`` (scaled as the others), and its P_0 [(rad/s)^2] at a (re-)
    #: initialisation, where it is set to 0. CHOSEN (docs/estimator.md, "Constant
    #: turn"): 0.5 rad/s standard deviation covers the tasks' turns (circular 3 cm/s on
    #: 0.25 m: 0.12 rad/s; turntable 0.10 m/s on 0.15 m: 0.67 rad/s)
    q_turn_acceleration: float = 1e-3
    initial_turn_rate_variance: float = 0.5**2
    #: constant_velocity: the object moves in the base's x-y plane and turns about z
    #: only (a conveyor, a turntable: the tasks of issue 17): v_z, w_x, w_y get neither
    #: noise nor initial variance and stay 0. Measured (linear 3 cm/s, half-resolution
    #: camera): without it the estimate's v_z was 10 mm/s off when the plan was asked,
    #: 7 cm of height at the grasp 7 s later, and the hand hit the object
    planar: bool = False

    def velocity_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(linear, angular) 0/1 masks of the velocity axes the filter estimates."""
        if self.planar:
            return np.array([1.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
        return np.ones(3), np.ones(3)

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
        if self.r_model not in ("constant", "distance"):
            raise EstimatorError(f"r_model must be 'constant' or 'distance', got {self.r_model!r}")
        for name in ("pixel_noise", "focal_px", "marker_baseline"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise EstimatorError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.motion_model not in ("still", "constant_velocity", "constant_turn"):
            raise EstimatorError("motion_model must be 'still', 'constant_velocity' or "
                                 f"'constant_turn', got {self.motion_model!r}")
        for name in ("q_linear_acceleration", "q_angular_acceleration",
                     "initial_linear_velocity_variance", "initial_angular_velocity_variance",
                     "q_turn_acceleration", "initial_turn_rate_variance"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise EstimatorError(f"{name} must be >= 0 and finite, got {getattr(self, name)}")
        if self.min_confirmations < 1:
            raise EstimatorError(f"min_confirmations must be >= 1, got {self.min_confirmations}")

    @property
    def moving(self) -> bool:
        """True for a model with the object's twist in the state (13, or 14 turning)."""
        return self.motion_model in ("constant_velocity", "constant_turn")

    @property
    def turning(self) -> bool:
        """True for the constant-turn model (state 14)."""
        return self.motion_model == "constant_turn"

    @property
    def gate_threshold(self) -> float:
        """Squared Mahalanobis distance above which a measurement is rejected."""
        if self.gate_probability >= 1.0:
            return math.inf
        return float(chi2.ppf(self.gate_probability, self.gate_dof))
