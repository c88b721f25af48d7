"""Object pose from vision, from the estimator, and the sim's ground truth."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BeforeValidator, Field, FiniteFloat, model_validator

from schemas.types import NonNegFloat, NonNegInt, Pose, Vec3, WireModel


class CameraPoseMeasurement(WireModel):
    """Object pose measured by vision in the OpenCV camera frame (x right, y down, z forward).

    ``pose_obj_in_cam`` maps object to camera coordinates; its quaternion is Hamilton,
    scalar first [w, x, y, z]. When ``status`` is ``"no_detection"`` the pose and the
    reprojection error are None. ``image_stamp`` is the exposure time [s] of the image.

    ``"rough"`` (issue 14): the markers seen fit a pose, but too few of them to trust it
    (one marker far away: ambiguous or ill conditioned, (3.6)). ``pose_obj_in_cam`` is
    the best candidate and ``alternatives`` the others that explain the corners almost
    as well (the planar ambiguity of one square); never a measurement for the filter,
    only a hint where to look from.
    """

    status: Literal["ok", "no_detection", "rough"]
    pose_obj_in_cam: Pose | None = None
    alternatives: list[Pose] = Field(default_factory=list, max_length=4)
    marker_ids: list[NonNegInt] = Field(default_factory=list)
    reprojection_rms_px: NonNegFloat | None = None  # [px]
    n_points: NonNegInt = 0
    image_stamp: FiniteFloat  # [s] sim time of exposure
    #: issue 19: the image's episode, frame number and release time (ImageHeader)
    episode: NonNegInt = 0
    frame_index: NonNegInt = 0
    release_stamp: FiniteFloat | None = None  # [s sim]

    @model_validator(mode="after")
    def _pose_iff_ok(self) -> CameraPoseMeasurement:
        if self.status in ("ok", "rough") and self.pose_obj_in_cam is None:
            raise ValueError(f"status {self.status!r} requires pose_obj_in_cam")
        if self.status == "no_detection" and self.pose_obj_in_cam is not None:
            raise ValueError("status 'no_detection' must not carry a pose")
        if self.status != "rough" and self.alternatives:
            raise ValueError("only a 'rough' measurement carries alternatives")
        return self


def _flatten_6x6(value: Any) -> Any:
    """Accept a 6x6 nested list / numpy array and store it row-major as 36 floats."""
    if hasattr(value, "tolist") and not isinstance(value, list):
        value = value.tolist()
    if isinstance(value, list) and len(value) == 6 and all(isinstance(r, list) for r in value):
        if any(len(r) != 6 for r in value):
            raise ValueError("nested covariance must be 6x6")
        return [x for row in value for x in row]
    return value


Cov6 = Annotated[
    list[FiniteFloat], BeforeValidator(_flatten_6x6), Field(min_length=36, max_length=36)
]


def _flatten_square(value: Any) -> Any:
    """Accept a square nested list / numpy array and store it row-major."""
    if hasattr(value, "tolist") and not isinstance(value, list):
        value = value.tolist()
    if isinstance(value, list) and value and all(isinstance(r, list) for r in value):
        return [x for row in value for x in row]
    return value


Cov12 = Annotated[
    list[FiniteFloat], BeforeValidator(_flatten_square), Field(min_length=144, max_length=144)
]


def _symmetric_check(flat: list[float], n: int, name: str) -> None:
    c = np.asarray(flat).reshape(n, n)
    if not np.allclose(c, c.T, rtol=1e-9, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")


class ObjectPoseEstimate(WireModel):
    """EKF estimate of the object pose in the robot base frame.

    ``covariance`` is 6x6, row-major, over [position (3) [m], rotation error (3) [rad]]
    where the rotation error is a small rotation vector in the base frame; it must be
    symmetric. The envelope's ``valid`` flag says whether the filter is initialised.
    Velocities are optional: a constant-velocity filter (issue 17) publishes them, and
    ``motion_covariance``, 12x12 row-major over [position (3), rotation error (3),
    linear velocity (3) [m/s, base], angular velocity (3) [rad/s, base]] (its top-left
    6x6 block is ``covariance``), from which a reader predicts the pose ahead
    (``models.prediction``).
    A constant-turn filter adds ``turn_rate`` [rad/s], the rate at which the linear
    velocity turns about the base z axis, and ``turn_covariance``, the last row of the
    13x13 covariance with the turn rate appended (its 12 cross-covariances with the
    entries above, then its variance).
    ``measurement_stamp`` is the image stamp [s sim] of the newest vision measurement
    the filter used (None before the first one): the link from an estimate back to
    the image it rests on. ``rough``: see the field.
    """

    pose_obj_in_base: Pose
    covariance: Cov6
    age_of_last_measurement: NonNegFloat  # [s] sim time since the last vision update
    #: a rough pose (issue 14) from a "rough" measurement while the filter has none:
    #: sent with ``valid=False``, a hint where to look from, never a grasp's input
    rough: bool = False
    measurement_stamp: FiniteFloat | None = None  # [s] sim time of that measurement's image
    linear_velocity: Vec3 | None = None  # [m/s] in base
    angular_velocity: Vec3 | None = None  # [rad/s] in base
    motion_covariance: Cov12 | None = None  # see the docstring
    turn_rate: FiniteFloat | None = None  # [rad/s] about base z, see the docstring
    turn_covariance: list[FiniteFloat] | None = Field(default=None, min_length=13,
                                                      max_length=13)
    episode: NonNegInt = 0  # the sim's episode of the joint state it is stamped with

    @model_validator(mode="after")
    def _symmetric(self) -> ObjectPoseEstimate:
        _symmetric_check(self.covariance, 6, "covariance")
        if self.motion_covariance is not None:
            _symmetric_check(self.motion_covariance, 12, "motion_covariance")
            if self.linear_velocity is None or self.angular_velocity is None:
                raise ValueError("motion_covariance goes with both velocities")
        if (self.turn_covariance is None) != (self.turn_rate is None):
            raise ValueError("turn_rate and turn_covariance go together")
        if self.turn_covariance is not None:
            if self.motion_covariance is None:
                raise ValueError("turn_covariance goes with motion_covariance")
            if not self.turn_covariance[12] >= 0.0:
                raise ValueError("the turn rate's variance must be >= 0")
        return self

    def covariance_matrix(self) -> np.ndarray:
        """The covariance as a (6, 6) float array."""
        return np.asarray(self.covariance, dtype=float).reshape(6, 6)

    def motion_covariance_matrix(self) -> np.ndarray | None:
        """``motion_covariance`` as a (12, 12) float array, None when not sent."""
        if self.motion_covariance is None:
            return None
        return np.asarray(self.motion_covariance, dtype=float).reshape(12, 12)

    def turn_motion_covariance_matrix(self) -> np.ndarray | None:
        """The 13x13 covariance over [pose (6), v (3), w (3), turn rate] of a
        constant-turn estimate; None without a turn rate."""
        if self.turn_covariance is None or self.motion_covariance is None:
            return None
        C = np.zeros((13, 13))
        C[:12, :12] = np.asarray(self.motion_covariance, dtype=float).reshape(12, 12)
        C[12, :] = C[:, 12] = self.turn_covariance
        return C


class Contact(WireModel):
    """One contact point between a robot link and a body, in the base frame."""

    link: str  # robot link name
    body: str  # other body name
    normal_force: NonNegFloat  # [N]
    position: Vec3  # [m] in base


#: the kinds of unsafe event the sim's safety monitor counts (services/sim/safety.py)
UNSAFE_KINDS = ("torque_saturation", "joint_position_limit", "joint_velocity_limit",
                "torque_rate", "self_collision", "support_collision", "object_force",
                "object_knocked")
UnsafeKind = Literal["torque_saturation", "joint_position_limit", "joint_velocity_limit",
                     "torque_rate", "self_collision", "support_collision", "object_force",
                     "object_knocked"]


class UnsafeEvent(WireModel):
    """The onset of an unsafe condition seen by the sim's safety monitor, from the
    physics' truth (evaluation only, never an input of the loop)."""

    kind: UnsafeKind
    t_sim: NonNegFloat  # [s] sim time the condition began
    where: str = Field(min_length=1)  # "joint 4", "link_a|link_b", a link, "object"
    value: FiniteFloat  # in the kind's SI unit (N m, rad, rad/s, N, m); 1 for a contact
    limit: FiniteFloat
    episode: NonNegInt = 0  # the sim's episode (resets so far), as in EpisodeResetReply


class GroundTruth(WireModel):
    """Simulator truth, for evaluation and logging only: never an input of the loop."""

    pose_obj_in_base: Pose
    pose_cam_in_base: Pose  # OpenCV camera frame in base
    contacts: list[Contact] = Field(default_factory=list)
    episode: NonNegInt = 0  # the sim's episode
    #: issue 17: the object's twist (its origin's velocity) and the moving support's
    #: pose, sent when the support moves (None for the still task)
    obj_linear_velocity: Vec3 | None = None  # [m/s] in base
    obj_angular_velocity: Vec3 | None = None  # [rad/s] in base
    pose_support_in_base: Pose | None = None
