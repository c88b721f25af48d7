"""What the object-pose EKF returns: the outcome of a measurement, the estimate (3.23)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

__all__ = ["Estimate", "Outcome"]

FloatArray = NDArray[np.float64]


class Outcome(StrEnum):
    """What :meth:`ObjectPoseFilter.on_measurement` did with a measurement."""

    INITIALISED = "initialised"  # first measurement: x_0 = y, P_0
    ACCEPTED = "accepted"  # measurement update applied at its stamp
    REINITIALISED = "reinitialised"  # too many rejections in a row: x_0 = y again
    GATED = "gated"  # rejected by an innovation gate (chi-square or distance)
    STALE = "stale"  # older than the history or than the last applied measurement
    DEFERRED = "deferred"  # newer than the newest joint state: applied later


@dataclass(frozen=True)
class Estimate:
    """The filter output (3.23) at ``stamp`` (the newest joint state) [s]."""

    stamp: float  # [s] time of the pose
    transform_object_to_base: FloatArray  # 4x4 H_0^o
    transform_object_to_camera: FloatArray  # 4x4 H_c^o
    covariance: FloatArray  # 6x6 over [position in base [m], rotation vector in base [rad]]
    age: float  # [s] now minus the stamp of the newest accepted measurement
    measurement_stamp: float  # [s] image stamp of that measurement (the newest one used)
    valid: bool  # initialised and age <= max_age
    #: 7 [r_c^o, d_c^o] (13 with v_o, w_o: constant velocity; 14 with omega: turn)
    state: FloatArray
    #: moving models only (None for the still one): the object's velocities in base,
    #: v_o [m/s] and w_o [rad/s], and the 12x12 covariance over [position [m], rotation
    #: vector [rad], v_o, w_o] in base (its top-left 6x6 is ``covariance``; 13x13 with
    #: the turn rate last for the constant-turn model)
    linear_velocity: FloatArray | None = None
    angular_velocity: FloatArray | None = None
    motion_covariance: FloatArray | None = None
    turn_rate: float | None = None  # [rad/s] constant turn: v_o's turn about base z
