"""Knobs of the online update (Sec. 4.5) and the diagonal of Q (4.68a)."""

from __future__ import annotations

from dataclasses import dataclass, field

from models.params import WRIST_FOLD_MAX_DEG

__all__ = ["OnlineConfig", "QPWeights"]


@dataclass(frozen=True)
class QPWeights:
    """Diagonal of Q (4.68a) per node quantity; d(dt) has its own weight [1/s^2]."""

    q: float = 1.0
    qd: float = 0.1
    u: float = 0.01
    dt: float = 1e4
    track: float = 1e6  # soft hand-pose tracking of the swing [1/m^2] (rotation x 0.01)


@dataclass(frozen=True)
class OnlineConfig:
    """Knobs of the online update (Sec. 4.5).

    Attributes:
        dt_prime: Delta t' [s sim] between t_act and valid-from (thesis: 0.5 s).
        stop_fraction: the approach loop runs while t_act < stop_fraction T1 (0.9).
        min_horizon: no approach update over a horizon shorter than this [s].
        ddt_max: upper bound of d(dt) in (4.68e) [s] (thesis 0.01 s).
        image_margin: [px] kept from the image border by the linearised (4.36).
        track_tol: half-width of the hard band around the linearised hand-pose
            tracking of the swing [m, m, m, rad, rad, rad]; inside it the tracking is
            a penalty (``QPWeights.track``): the kept velocities at the swing's ends
            (thesis) make exact rigid tracking infeasible for a rotated pose.
        verify_rate_hz: grid of the re-check of an update's limits [Hz].
        ik_margin: relative joint-limit margin of the closed-form IK of the moved grasp
            pose (q_max (1 - margin)); the QP's joint bounds use the same 0.5 %.
        regrasp: re-select phi_g when the moved grasp pose is out of reach (the update
            is not dropped); False = thesis (the update fails, the old end is kept).
        regrasp_step_deg, regrasp_max_deg: the re-selection tests grasp angles in
            steps of this [deg] up to this far [deg] from the current one.
        wrist_fold_max_deg: the QPs keep |q6| <= this [deg] (or the plan's own |q6|
            where that is larger), as the offline problems do; None = no such bound.
        swing_updates: a moving object's segment 2 is also updated while it runs
            (``services.planner.online.swing``). Off by default: on unseen seeds it
            did not lower the error once the fingers closed (docs/models.md).
    """

    dt_prime: float = 0.1
    stop_fraction: float = 0.9
    min_horizon: float = 0.2
    ddt_max: float = 0.01
    image_margin: float = 20.0
    track_tol: tuple[float, ...] = (0.005, 0.005, 0.005, 0.05, 0.05, 0.05)
    verify_rate_hz: float = 250.0
    ik_margin: float = 0.005
    regrasp: bool = True
    regrasp_step_deg: float = 0.5
    regrasp_max_deg: float = 30.0
    wrist_fold_max_deg: float | None = WRIST_FOLD_MAX_DEG
    swing_updates: bool = False
    weights: QPWeights = field(default_factory=QPWeights)
