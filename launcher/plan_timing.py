"""When a moving object's estimate is good enough to plan on (issue 17).

A still object is planned on at its first valid estimate (the thesis). A moving one is
planned for the pose its estimate predicts at the grasp time, several seconds ahead
(``--plan-lead`` plus T1), so its velocity must have settled first: the constant-velocity
filter starts from rest with a wide velocity variance, and a plan made on its first
estimate aims centimetres off, more than the online updates absorb (measured, linear
3 cm/s, seed 1: a plan on the first estimate at 0.28 s was aimed 22-48 mm off, and every
approach update failed its verification). The launcher therefore waits until the
estimate's velocity standard deviation (the largest of the 3x3 velocity block of
``motion_covariance``) is at most :data:`PLAN_VELOCITY_STD_MPS`, or at most
:data:`PLAN_VELOCITY_WAIT_S` after the first valid estimate (then plans on what it has).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PLAN_VELOCITY_STD_MPS", "PLAN_VELOCITY_WAIT_S", "PlanReadiness",
           "velocity_std"]

#: [m/s] CHOSEN: the filter's covariance is conservative (Table A.5's R): at linear
#: 3 cm/s its velocity std fell to 10 mm/s at 1.8 s while the velocity was already
#: within 1 mm/s of the truth; its floor is ~4.5 mm/s
PLAN_VELOCITY_STD_MPS = 0.010
PLAN_VELOCITY_WAIT_S = 3.0  # [s sim] after the first valid estimate, plan anyway


def velocity_std(est) -> float | None:
    """The largest velocity standard deviation [m/s] of an ``ObjectPoseEstimate``
    (None when it carries no motion covariance: a still-object filter).

    A constant-turn estimate's velocity is given its turn rate (the Schur complement
    ``P_vv - P_vw P_ww^-1 P_wv`` of the 13x13, w the turn rate): the turn is learnt
    from the path's curvature, which takes seconds to show, and its initial variance
    spreads the velocity's direction until then. Measured at 9cbc6f1 (linear 5 cm/s,
    seeds 100-109): with the marginal std the plans came 1.4 s later than the
    constant-velocity filter's (the 3 s cap), the median time to grasp 9.7 s against
    8.1 s; the online updates follow the turn rate as it settles."""
    cov = getattr(est, "motion_covariance", None)
    if cov is None:
        return None
    full = getattr(est, "turn_motion_covariance_matrix", lambda: None)()
    if full is not None and full[12, 12] > 0.0:
        block = full[6:9, 6:9] - np.outer(full[6:9, 12], full[6:9, 12]) / full[12, 12]
    else:
        block = np.asarray(cov, dtype=float).reshape(12, 12)[6:9, 6:9]
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (block + block.T)).max(), 0.0)))


class PlanReadiness:
    """Whether to plan on a valid estimate (module docstring); remembers the stamp of
    the first valid one since :meth:`restart` (a new view restarts it)."""

    def __init__(self, max_std: float = PLAN_VELOCITY_STD_MPS,
                 max_wait: float = PLAN_VELOCITY_WAIT_S) -> None:
        self.max_std, self.max_wait = max_std, max_wait
        self.first_valid: float | None = None

    def restart(self) -> None:
        """Forget the first valid estimate (after an observation move)."""
        self.first_valid = None

    def ready(self, stamp: float, est) -> bool:
        """For a valid, non-rough estimate at ``stamp`` [s sim]: plan now?"""
        if self.first_valid is None:
            self.first_valid = stamp
        std = velocity_std(est)
        return (std is None or std <= self.max_std
                or stamp >= self.first_valid + self.max_wait)
