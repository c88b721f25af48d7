"""Plan requests, plans made of B-spline segments, and online trajectory updates."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, FiniteFloat, model_validator

from schemas.types import (
    NonNegFloat,
    NonNegInt,
    Pose,
    PosFloat,
    Vec3,
    Vec4,
    Vec7,
    VecN,
    WireModel,
)


class PlanOptions(WireModel):
    """Options of an offline planning request."""

    start_state: str | None = None  # named start state, e.g. "a" or "b"
    variant: str = "default"  # planner problem variant
    nodes: int = Field(default=50, ge=2)  # collocation nodes N
    deadline_s: PosFloat | None = None  # [s] wall-clock budget of the planner; None: default
    #: [s sim] a re-plan of a plan not yet started (issue 17): a plan that could only
    #: start after this (the solve took too long) is refused and not published, so the
    #: arm keeps the plan it has; None: a late plan starts later (the arm waits at rest)
    latest_start_s: FiniteFloat | None = None


class PlanRequest(WireModel):
    """Ask the planner for a grasp plan from ``q0`` towards an object pose."""

    request_id: str = Field(min_length=1)
    q0: Vec7  # [rad]
    pose_obj_in_base: Pose
    options: PlanOptions = Field(default_factory=PlanOptions)
    q_goal: Vec7 | None = None  # [rad] goal of the retreat (6.2); None: the scenario's q_T
    t_start: FiniteFloat = 0.0  # [s] sim time at which the plan starts (segment times absolute)
    #: issue 17, a moving object: the estimate's velocities [m/s], [rad/s] (base) and
    #: the sim time [s] its pose is for; the planner aims at the pose they predict at
    #: the grasp time (a planner built for a moving target; None: a still object)
    obj_linear_velocity: Vec3 | None = None
    obj_angular_velocity: Vec3 | None = None
    pose_stamp: FiniteFloat | None = None
    #: [rad/s] a constant-turn estimate's turn rate of the linear velocity about base z
    obj_turn_rate: FiniteFloat | None = None


class BSplineSegment(WireModel):
    """A B-spline of ``degree`` in ``dim`` dimensions over [t_start, t_start + duration].

    ``knots`` are on the normalised parameter (any non-decreasing sequence); there are
    ``len(knots) - degree - 1`` control points, each of length ``dim``.
    """

    name: Literal["approach", "grasp", "retreat", "fingers"]
    t_start: FiniteFloat  # [s] sim time
    duration: PosFloat  # [s]
    degree: int = Field(default=3, ge=1, le=7)
    dim: int = Field(ge=1)
    knots: VecN
    control_points: list[VecN]

    @model_validator(mode="after")
    def _consistent(self) -> BSplineSegment:
        n_ctrl = len(self.control_points)
        if n_ctrl < self.degree + 1:
            raise ValueError(f"need at least degree+1 = {self.degree + 1} control points")
        if len(self.knots) != n_ctrl + self.degree + 1:
            raise ValueError(
                f"len(knots) must be n_ctrl + degree + 1 = {n_ctrl + self.degree + 1}, "
                f"got {len(self.knots)}"
            )
        if any(b < a for a, b in zip(self.knots, self.knots[1:], strict=False)):
            raise ValueError("knots must be non-decreasing")
        if any(len(p) != self.dim for p in self.control_points):
            raise ValueError(f"every control point must have dim = {self.dim} entries")
        return self


class SolverStats(WireModel):
    """What one solver run did (which problem, how long, did it succeed)."""

    problem: str  # e.g. "4.30", the thesis problem number
    success: bool
    status: str  # solver's own status string
    iterations: NonNegInt
    build_time_s: NonNegFloat  # [s] wall clock
    solve_time_s: NonNegFloat  # [s] wall clock
    objective: FiniteFloat | None = None


class GraspInfo(WireModel):
    """The grasp the plan ends in."""

    phi_g: FiniteFloat  # [rad] grasp angle about the object
    q_G: Vec4  # noqa: N815  [rad] final hand grasp state (thesis notation)


class PlanFailure(WireModel):
    """Why no plan was made: the thesis problem that failed (e.g. "4.30") and the reason."""

    problem: str  # "4.7" .. "4.46", "verification", "request", "planner" or "late"
    # reason: human text; exactly "deadline" when the request's deadline ran out
    reason: str
    solver_stats: list[SolverStats] = Field(default_factory=list)


class Plan(WireModel):
    """A full plan: versioned by ``revision``, answering ``request_id``.

    A planner that fails replies with a ``Plan`` whose ``failure`` is set and whose
    ``segments`` are empty (a typed failure rather than a transport error).
    ``margins`` holds the worst margin of each verification check (name -> value in the
    check's unit, positive = inside the limit).
    """

    revision: NonNegInt
    request_id: str
    segments: list[BSplineSegment]
    solver_stats: list[SolverStats] = Field(default_factory=list)
    grasp: GraspInfo | None = None
    failure: PlanFailure | None = None
    margins: dict[str, FiniteFloat] = Field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True for a plan, False for a typed failure."""
        return self.failure is None


class TrajectoryUpdate(WireModel):
    """Replace segments of plan ``base_revision`` from sim time ``valid_from`` on.

    ``compute_wall_ms`` is the planner's wall time of this update's IK + QP (4.68) +
    re-interpolation (None when not measured, e.g. older senders).
    """

    base_revision: NonNegInt
    revision: NonNegInt
    valid_from: FiniteFloat  # [s] sim time
    segments: list[BSplineSegment] = Field(min_length=1)
    compute_wall_ms: NonNegFloat | None = None  # [ms wall]

    @model_validator(mode="after")
    def _newer(self) -> TrajectoryUpdate:
        if self.revision <= self.base_revision:
            raise ValueError("revision must be greater than base_revision")
        return self


class RevisionAck(WireModel):
    """The controller's answer to a plan or an update: which revisions it holds.

    Published at once after every plan or update the controller handled (``handled``
    is that revision, ``result`` what became of it, ``reason`` the named rejection
    reason: ``stale``, ``out_of_order``, ``duplicate``, ``past``, ``non_finite``,
    ``malformed``, ``jump``, ``plan_in_past``, ``plan_unusable``; empty when accepted),
    and with every heartbeat as a ``report`` (``handled`` None), so that a restarted
    controller is seen before it handles anything. ``accepted`` is the newest accepted
    revision (pending or applied), ``active`` the one being executed, ``seen`` the
    newest received; None for none. The planner's online loop bases its next update on
    ``accepted``.
    """

    result: Literal["accepted", "rejected", "report"]
    handled: NonNegInt | None = None
    reason: str = ""
    accepted: NonNegInt | None = None
    active: NonNegInt | None = None
    seen: NonNegInt | None = None

    @model_validator(mode="after")
    def _handled_iff_answer(self) -> RevisionAck:
        if (self.handled is None) != (self.result == "report"):
            raise ValueError("an answer names the revision it handled; a report names none")
        return self


class MoveRequest(WireModel):
    """Ask the planner for a rest-to-rest joint move ``q0`` -> ``q_goal`` (no grasp), e.g.
    to an observation pose when the object is not in view from the start state."""

    request_id: str = Field(min_length=1)
    q0: Vec7  # [rad]
    q_goal: Vec7  # [rad]
    t_start: FiniteFloat = 0.0  # [s] sim time at which the move starts


class ViewRequest(WireModel):
    """Ask the planner for an observation view and the (4.46) move there (issue 14):
    from ``q0`` [rad], to look at the object at ``pose_obj_in_base`` (``rough``: a rough
    pose, the view must also see it off by its uncertainty), or, with no pose, the next
    view of a search over the (6.3) region that the views ``q_taken`` [rad] (the current
    one included) do not cover. ``reason`` is why the episode looks again (logged)."""

    request_id: str = Field(min_length=1)
    q0: Vec7  # [rad]
    t_start: FiniteFloat = 0.0  # [s] sim time at which the move starts
    pose_obj_in_base: Pose | None = None
    rough: bool = False
    q_taken: list[Vec7] = Field(default_factory=list, max_length=32)
    reason: str = ""


class ObservationView(WireModel):
    """The view the planner chose (``services.planner.viewpoint.View``)."""

    q_goal: Vec7  # [rad]
    pose_cam_in_base: Pose  # H_0^c at q_goal
    target_in_base: Vec3  # [m] the point looked at
    source: Literal["pose", "search"]
    markers_expected: list[NonNegInt] = Field(default_factory=list)  # for a pose
    translation_std: NonNegFloat | None = None  # [m] predicted PnP 1-sigma
    rotation_std: NonNegFloat | None = None  # [rad]
    covers: NonNegInt = 0  # search: hypotheses of the region newly covered
    move_time_bound_s: NonNegFloat  # [s] slowest joint at qd_max
    distance_m: NonNegFloat  # camera to target
    elevation_deg: FiniteFloat
    azimuth_deg: FiniteFloat
    roll_deg: FiniteFloat


class ViewReply(WireModel):
    """The move to the view (a ``Plan`` of one segment, published to the controller as
    a move is) and the view; a typed failure (``plan.failure``, problem ``"view"`` when
    no view passes) has no view."""

    plan: Plan
    view: ObservationView | None = None

    @model_validator(mode="after")
    def _view_iff_ok(self) -> ViewReply:
        if self.plan.ok != (self.view is not None):
            raise ValueError("a view goes with a plan, a failure has none")
        return self


class StudyRequest(WireModel):
    """Ask a planner for one pose of the offline Monte-Carlo study (Sec. 6.3, issue 16;
    ``services.planner.study``): the object pose of seed ``seed`` drawn as in (6.3),
    the robot at (6.1a) or (6.1b), planned with ``variant`` in a single pass and with its
    retries, and, with ``printed``, with the printed formulation too."""

    request_id: str = Field(min_length=1)
    seed: NonNegInt
    start_state: Literal["a", "b"] = "a"
    variant: Literal["default", "thesis", "thesis-literal", "thesis-robot"] = "default"
    printed: bool = True
    warm_up: bool = False  # only build the planners this study needs (an empty row)
    #: [s] IPOPT's max_wall_time for every solve of the study (None: the variant's, 10 s):
    #: Table 6.1 counts IPOPT's own verdict, which a loaded machine's clock must not cut
    max_wall_time_s: PosFloat | None = None


class StudyReply(WireModel):
    """One pose's row of the study (the JSON object ``bench.offline_planning`` keeps per
    pose: solved flags, causes, wall times); ``error`` instead when the pose raised."""

    request_id: str
    row_json: str = Field(default="", max_length=1_000_000)
    error: str = ""
