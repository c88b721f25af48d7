"""Extended Kalman filter of the object pose relative to the eye-in-hand camera (Sec. 3.2).

One concept per module: :mod:`.model` (process and measurement model, Jacobians
(3.16)-(3.21), output map (3.23)), :mod:`.config` (tuning, Table A.5), :mod:`.history`
(the measurement-replay history), :mod:`.results` (outcome of a measurement, the
estimate), :mod:`.filter` (the filter on filterpy), :mod:`.moving` (the
constant-velocity model of a moving object, issue 17). Design notes: docs/estimator.md.
"""

from services.estimator.ekf.config import THESIS_FILTER_DT, FilterConfig, q_diag_for_step
from services.estimator.ekf.filter import ObjectPoseFilter
from services.estimator.ekf.model import (
    distance_measurement_covariance,
    measurement_covariance,
    noise_jacobian,
    output_jacobian,
    state_rate,
    transition,
)
from services.estimator.ekf.results import Estimate, Outcome
from services.estimator.errors import EstimatorError

__all__ = [
    "THESIS_FILTER_DT",
    "Estimate",
    "EstimatorError",
    "FilterConfig",
    "ObjectPoseFilter",
    "Outcome",
    "distance_measurement_covariance",
    "measurement_covariance",
    "noise_jacobian",
    "output_jacobian",
    "q_diag_for_step",
    "state_rate",
    "transition",
]
