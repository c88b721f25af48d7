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

__all__ = ["PLAN_VELOCITY_STD_MPS", "PLAN_VELOCITY_WAIT_S", "TURN_VISIBLE_RADPS",
           "PlanReadiness", "turning_visibly", "velocity_std"]

#: [m/s] CHOSEN: the filter's covariance is conservative (Table A.5's R): at linear
#: 3 cm/s its velocity std fell to 10 mm/s at 1.8 s while the velocity was already
#: within 1 mm/s of the truth; its floor is ~4.5 mm/s
PLAN_VELOCITY_STD_MPS = 0.010
PLAN_VELOCITY_WAIT_S = 3.0  # [s sim] after the first valid estimate, plan anyway
#: [rad/s] a turn rate above this is a visible turn. CHOSEN from the constant-turn
#: filter's |turn rate| at 2 s and 3 s (``python -m bench.turn_model --n 6 --seed 0
#: --duration 4 --tasks linear:0.05 linear:0.10 circular:0.03 turntable:0.10``, 10 Hz,
#: 1-3 mm): a line's 0.001-0.020 at 2 s and 3 s (5 and 10 cm/s), the turntable's
#: (0.67 rad/s) 0.41-0.46 at 2 s, the circle's (0.12 rad/s) 0.012-0.023 at 2 s and
#: 0.066-0.088 at 3 s. An absolute bound, not a test on the filter's own std, which
#: Table A.5's R makes ~10x too wide
TURN_VISIBLE_RADPS = 0.05


def velocity_std(est, given_turn: bool = True) -> float | None:
    """The largest velocity standard deviation [m/s] of an ``ObjectPoseEstimate``
    (None when it carries no motion covariance: a still-object filter).

    ``given_turn``: a constant-turn estimate's velocity given its turn rate (the Schur
    complement ``P_vv - P_vw P_ww^-1 P_wv`` of the 13x13, w the turn rate), else the
    marginal. The turn is learnt from the path's curvature, which takes seconds to
    show, and its initial variance spreads the velocity's direction until then
    (:meth:`PlanReadiness.ready` says which it takes when)."""
    cov = getattr(est, "motion_covariance", None)
    if cov is None:
        return None
    full = getattr(est, "turn_motion_covariance_matrix", lambda: None)()
    if given_turn and full is not None and full[12, 12] > 0.0:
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
        """For a valid, non-rough estimate at ``stamp`` [s sim]: plan now?

        An object that looks straight (no turn rate, or one of at most
        :data:`TURN_VISIBLE_RADPS`) once its velocity given the turn has settled; a
        visibly turning one once its marginal velocity has (its turn known well enough
        to aim along the arc). Measured, seeds 100-109: the
        marginal std for every task (9cbc6f1) planned 1.4 s later on the line (time to
        grasp median 9.7 s against 8.1 s); the std given the turn for every task
        (57d15c3) aimed the turntable (0.67 rad/s) 0.23-0.40 m off, a straight line's
        prediction, and two circular seeds 35-43 mm off. Either way at most
        ``max_wait`` after the first valid estimate."""
        if self.first_valid is None:
            self.first_valid = stamp
        std = velocity_std(est, given_turn=not turning_visibly(est))
        return (std is None or std <= self.max_std
                or stamp >= self.first_valid + self.max_wait)


def turning_visibly(est) -> bool:
    """Whether a constant-turn estimate's turn rate is above :data:`TURN_VISIBLE_RADPS`
    (False without one)."""
    rate = getattr(est, "turn_rate", None)
    return rate is not None and abs(float(rate)) > TURN_VISIBLE_RADPS
