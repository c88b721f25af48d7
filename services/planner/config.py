"""Planner options: node counts, formulation variants, margins and IPOPT settings.

Every option that changes a thesis formulation keeps the thesis' version selectable;
the default is the variant this project measured to be more reliable (see the
``bench.offline_planning`` report). SI units throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from models.params import LIMITS, WRIST_FOLD_MAX_DEG

GraspChoice = Literal["norm", "height"]
Sign417 = Literal["max", "min", "auto"]
TorqueModelName = Literal["bound", "exact"]

#: [m] (4.19c) tolerance of ``PlannerConfig.thesis``. CHOSEN above the smallest one at
#: which the finger problem is feasible for the printed (4.17) optimum at N_G = 10,
#: 1.24 mm for |dy_G| = 30 mm (``python -m bench.finger_feasibility``, docs/models.md).
THESIS_Y_TOL = 0.0015
#: ``margin_qd`` of a planner built for a moving target (``PlannerConfig.moving``).
#: CHOSEN above the online grasp QP's 6 % joint-speed margin: a moving object's swing
#: (4.30) found near a joint's speed limit leaves that QP no room, and every update of
#: segments 2, 3 is infeasible (measured, pose 1 at 3.6 cm/s: joint 4 at 97.5 % of its
#: limit with the default 2 %, all grasp updates infeasible; with 8 %: 59 %, all
#: feasible; tests/test_planner_moving.py)
MOVING_MARGIN_QD = 0.08
#: [s] the lower bound of T1 of a planner built for a moving target (Table A.8: 4 s for
#: the still object). CHOSEN: with it the time-optimal (4.44) ends at T1 = 2.37-2.58 s,
#: verified (joint, speed, torque limits at 1 kHz), for poses 0-5 at 5 cm/s; a moving
#: object travels while the arm approaches (1.5 s less: 7.5 cm at 5 cm/s)
MOVING_T1_MIN_S = 2.0


@dataclass(frozen=True)
class PlannerConfig:
    """All knobs of the offline planner (Sec. 4.1-4.4).

    Attributes:
        n_approach: N of (4.44), nodes N + 1 (thesis: not given).
        n_grasp: N_G of (4.19) and (4.30), nodes N_G + 1 (thesis: not given).
        n_retreat: N of (4.46).
        grasp_choice: (4.13) reading: ``"norm"`` compares ||d_0^c|| as printed,
            ``"height"`` the camera height above the support (digest reading).
        grasp_fallback: on a failure downstream, retry with the other grasp frame
            (g / g~) and the other sign of (4.17). Off = thesis (one attempt).
        sign_417: sign of the cost of (4.17): ``"max"`` J = -s^2 (hand origin as high
            above G as possible), ``"min"`` J = +s^2, ``"auto"`` both, the one with the
            larger s_zGh first.
        finger_reach_fraction: (4.17) also bounds |q_h,T2 - q_h,0| by this fraction of
            what the fingers can cover in T2 under the acceleration bounds (bang-bang
            a T2^2 / 4), so that (4.19) is feasible; None = thesis (no such bound).
        finger_reach_grid: that reach is the stroke the trapezoidal grid of (4.19)
            allows under the finger bounds as the NLP sets them (margins included),
            ``services.planner.finger_reach.grid_reach``; False = the continuous
            bang-bang stroke of the raw bounds.
        finger_y_tol: (4.19c) relaxed to |y_G,k - linear| <= this [m]; 0 = (4.19c)
            exactly, which no pose can meet (docs/models.md, "The finger problem").
        torque_model: ``"bound"`` = (4.33), Coriolis replaced by its bound C_bar of
            Table A.8; ``"exact"`` = (4.31) with C(q, qd) qd in the NLP.
        funnel_sigma2: (sigma_x^2, sigma_y^2) of (4.39) [m^2]; the thesis prints
            "5 mm, 2 mm", read as 0.005 m^2 and 0.002 m^2 (see the digest).
        funnel_height: z_G of (4.38)-(4.39) [m].
        camera_min_depth: the object origin must stay this far in front of the camera
            [m] (keeps (4.34b) defined; not in the thesis).
        match_junction_acceleration: also pin u at the junctions (u_1,N = u_2,0,
            u_3,0 = u_2,N_G) so that the acceleration is continuous; the thesis pins
            only the states (4.44c), (4.46c).
        effort_from_zero: the effort sum of (4.3a) includes u_0 (printed: k = 1..N).
        margin_qd, margin_tau, margin_q: relative shrink of the NLP bounds so that the
            interpolated splines (checked at 1 kHz) stay inside the true limits.
        margin_finger_acc: the same for the finger accelerations (bang-bang profiles
            overshoot most in the spline's acceleration channel).
        funnel_margin: (4.43) as s_z >= funnel_margin [m] at all nodes but the last.
        funnel_midpoints: also impose (4.43) at the interval midpoints (cubic Hermite of
            the node states); False = nodes only, as printed.
        reach_select: (4.7) among the reachable grasp angles: the grasp angle with
            the largest s_zg^2 whose hand pose (4.10) (of the (4.13) candidates, in
            their order) the closed-form IK reaches with ``reach_margin``; False =
            thesis ((4.7) as printed, an unreachable optimum fails or falls back).
        reach_margin: relative joint-limit margin of that reachability test and of the
            grasp pose's IK (q_max (1 - margin)); the swing nodes use ``margin_q``.
        reach_stretch_m: the grasp pose's wrist point must also stay this far [m] short
            of full stretch (|W - S| <= 0.82 m - this): the swing (4.30) moves the
            wrist outward, and from a nearly stretched arm it leaves the reach or
            (4.30) becomes infeasible (measured: start poses with |W - S| >= 0.794 m).
        reach_step_deg: grid of grasp angles searched by ``reach_select`` [deg].
        max_attempts: at most this many passes (4.17) -> (4.46) per request.
        max_iter, tol, max_wall_time: IPOPT settings per problem.
        t1_min: the lower bound of T1 in (4.44) [s]; None = Table A.8 (4 s).
        wrist_fold_max_deg: |q6| <= this [deg] at every node of (4.30), (4.44), (4.46),
            widened to the |q6| of each problem's fixed ends
            (``models.params.WRIST_FOLD_MAX_DEG``: links 5 and 7 touch beyond it);
            None = the thesis (Table A.8's joint limit only).
        moving_target: issue 17: build (4.30) and (4.44) for an object that moves at a
            constant velocity v_o [m/s, base] (a parameter of each solve): the object
            origin of (4.34)-(4.36) and the funnel (4.38)-(4.43) at node k of (4.44) are
            those of the pose at the grasp time moved by v_o (t_k - T1), the grasp point
            of (4.21)-(4.26) at node k of (4.30) moved by v_o t_k. False = the thesis'
            still object (the problems as printed, unchanged).
    """

    n_approach: int = 20
    n_grasp: int = 10
    n_retreat: int = 20
    grasp_choice: GraspChoice = "norm"
    grasp_fallback: bool = True
    sign_417: Sign417 = "auto"
    finger_reach_fraction: float | None = 0.8
    finger_reach_grid: bool = False
    finger_y_tol: float = 0.003
    torque_model: TorqueModelName = "bound"
    funnel_sigma2: tuple[float, float] = (0.005, 0.002)
    funnel_height: float = 0.2
    camera_min_depth: float = 0.05
    match_junction_acceleration: bool = True
    effort_from_zero: bool = True
    margin_q: float = 0.005
    margin_qd: float = 0.02
    margin_tau: float = 0.02
    margin_finger_acc: float = 0.06
    funnel_margin: float = 0.001
    funnel_midpoints: bool = True
    reach_select: bool = True
    reach_margin: float = 0.02
    reach_stretch_m: float = 0.04
    reach_step_deg: float = 1.0
    max_attempts: int = 8
    max_iter: int = 300
    tol: float = 1e-6
    max_wall_time: float = 10.0
    ipopt_extra: dict[str, float | int | str] = field(default_factory=dict)
    moving_target: bool = False
    t1_min: float | None = None
    wrist_fold_max_deg: float | None = WRIST_FOLD_MAX_DEG

    def t1_lower(self) -> float:
        """T1's lower bound [s] of (4.44): ``t1_min``, or Table A.8's."""
        return float(LIMITS.t1_range[0] if self.t1_min is None else self.t1_min)

    @classmethod
    def moving(cls) -> PlannerConfig:
        """The default planner built for a moving target (issue 17), with the joint-speed
        margin that leaves the online updates of the swing their room
        (:data:`MOVING_MARGIN_QD`) and a shorter T1 (:data:`MOVING_T1_MIN_S`)."""
        return cls(moving_target=True, margin_qd=MOVING_MARGIN_QD, t1_min=MOVING_T1_MIN_S)

    @classmethod
    def thesis_robot(cls) -> PlannerConfig:
        """The robot problems (4.30), (4.44), (4.46) and the pipeline as printed (one
        attempt, effort from k = 1, no acceleration pinning), with the two finger fixes
        that this object needs for (4.19) to be feasible at all."""
        return cls(grasp_fallback=False, match_junction_acceleration=False, sign_417="max",
                   effort_from_zero=False, funnel_midpoints=False, funnel_margin=0.0,
                   reach_select=False, wrist_fold_max_deg=None)

    @classmethod
    def thesis(cls) -> PlannerConfig:
        """The thesis' formulation as printed, in the one reading under which its finger
        problem (4.19) is feasible (docs/models.md, "The finger problem (4.17)-(4.19)"):
        one attempt at the (4.7) optimum, the printed costs and bounds (no margins, no
        junction acceleration, no funnel margin), and

        - (4.17) ends within the stroke that (4.19) can cover on its grid under the
          printed bounds (``finger_reach_grid``, fraction 1), and
        - (4.19c) holds at the nodes to within ``THESIS_Y_TOL``: exactly, it cannot hold
          together with rest-to-rest (4.19d) and the bound (4.19f).
        """
        return cls(grasp_fallback=False, match_junction_acceleration=False, sign_417="max",
                   finger_reach_fraction=1.0, finger_reach_grid=True,
                   finger_y_tol=THESIS_Y_TOL, effort_from_zero=False,
                   funnel_midpoints=False, funnel_margin=0.0, reach_select=False,
                   margin_q=0.0, margin_qd=0.0, margin_tau=0.0, margin_finger_acc=0.0,
                   wrist_fold_max_deg=None)

    @classmethod
    def thesis_literal(cls) -> PlannerConfig:
        """Every symbol as printed, (4.19c) exact and (4.17) without a reach bound: (4.19)
        is infeasible for every pose (kept to show it; docs/models.md)."""
        return replace(cls.thesis(), finger_reach_fraction=None, finger_reach_grid=False,
                       finger_y_tol=0.0)
