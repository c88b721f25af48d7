"""The object pose estimator: EKF of Sec. 3.2 (pure core) and its Zenoh node."""

from services.estimator.ekf import Estimate, FilterConfig, ObjectPoseFilter, Outcome
from services.estimator.errors import EstimatorError

__all__ = ["Estimate", "EstimatorError", "FilterConfig", "ObjectPoseFilter", "Outcome"]
