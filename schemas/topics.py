"""The topic registry, as data: key, message type, rate and quality of service.

Keys are suffixes; the bus prefixes them with ``dyngrasp/<run_id>/``. A key containing
``{service}`` is a template: publishers resolve it, subscribers may use its wildcard.

Quality of service, argued:

* ``block`` congestion control for everything that must not be lost: images (large,
  the Zenoh default drops what it cannot queue within ~1 ms), plans and updates,
  vision measurements, torque and finger commands (in lockstep the sim waits for each
  command; a dropped one is a deadline miss).
* ``drop`` for latest-wins state streams: joint states at 1 kHz, the clock, the truth
  and heartbeats. A slow consumer must never stall the physics loop; a stale state is
  worthless, and every receiver counts sequence gaps, so a drop is never silent.
* ``real_time`` priority and ``express`` (no batching) for the 1 kHz control loop.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from enum import StrEnum

from schemas.image import CameraImage
from schemas.perception import (
    CameraPoseMeasurement,
    GroundTruth,
    ObjectPoseEstimate,
    UnsafeEvent,
)
from schemas.planning import (
    MoveRequest,
    Plan,
    PlanRequest,
    RevisionAck,
    StudyReply,
    StudyRequest,
    TrajectoryUpdate,
    ViewReply,
    ViewRequest,
)
from schemas.robot import Clock, FingerVelocityCommand, JointState, JointTorqueCommand
from schemas.system import EpisodeResetReply, EpisodeResetRequest, SimHalt, Status, SyncProgress


class Reliability(StrEnum):
    RELIABLE = "reliable"
    BEST_EFFORT = "best_effort"


class Congestion(StrEnum):
    BLOCK = "block"
    DROP = "drop"


class Priority(StrEnum):
    """Zenoh priorities, highest first."""

    REAL_TIME = "real_time"
    INTERACTIVE_HIGH = "interactive_high"
    INTERACTIVE_LOW = "interactive_low"
    DATA_HIGH = "data_high"
    DATA = "data"
    DATA_LOW = "data_low"
    BACKGROUND = "background"


_TEMPLATE = re.compile(r"\{(\w+)\}")


@dataclass(frozen=True)
class TopicSpec:
    """One published stream."""

    key: str  # suffix under the run namespace, e.g. "sim/joint_state"
    msg_type: type
    rate_hz: float | None  # nominal rate; None: on demand
    reliability: Reliability = Reliability.RELIABLE
    congestion: Congestion = Congestion.BLOCK
    priority: Priority = Priority.DATA
    express: bool = False
    description: str = ""

    @property
    def is_template(self) -> bool:
        """True when the key still contains ``{placeholders}``."""
        return bool(_TEMPLATE.search(self.key))

    @property
    def pattern(self) -> str:
        """The key with each placeholder replaced by the ``*`` wildcard."""
        return _TEMPLATE.sub("*", self.key)

    def resolve(self, **params: str) -> TopicSpec:
        """A copy with placeholders filled, e.g. ``STATUS.resolve(service="vision")``."""
        for value in params.values():
            if not value or any(c in value for c in "/*$?#"):
                raise ValueError(f"invalid key chunk {value!r}")
        try:
            key = self.key.format(**params)
        except KeyError as exc:
            raise ValueError(f"missing placeholder {exc} for key {self.key!r}") from None
        return replace(self, key=key)


@dataclass(frozen=True)
class QuerySpec:
    """A request/reply key served by a queryable."""

    key: str
    request_type: type
    reply_type: type
    timeout_s: float
    description: str = ""


JOINT_STATE = TopicSpec(
    "sim/joint_state", JointState, 1000.0, congestion=Congestion.DROP,
    priority=Priority.REAL_TIME, express=True, description="arm and hand joint state",
)
IMAGE = TopicSpec(
    "sim/image", CameraImage, 30.0, priority=Priority.DATA,
    description="eye-in-hand camera image (rate bounded by the renderer in simulation)",
)
CLOCK = TopicSpec(
    "sim/clock", Clock, 1000.0, congestion=Congestion.DROP, priority=Priority.REAL_TIME,
    express=True, description="simulation time",
)
TRUTH = TopicSpec(
    "sim/truth", GroundTruth, 100.0, congestion=Congestion.DROP, priority=Priority.DATA_LOW,
    description="ground truth, evaluation and logging only",
)
UNSAFE = TopicSpec(
    "sim/unsafe", UnsafeEvent, None, priority=Priority.DATA_LOW,
    description="onsets of unsafe conditions from the sim's safety monitor (evaluation only)",
)
CAMERA_POSE = TopicSpec(
    "vision/camera_pose", CameraPoseMeasurement, 30.0, priority=Priority.INTERACTIVE_LOW,
    express=True, description="object pose in the OpenCV camera frame, one per image",
)
OBJECT_POSE = TopicSpec(
    "estimator/object_pose", ObjectPoseEstimate, 100.0, priority=Priority.INTERACTIVE_LOW,
    express=True, description="EKF object pose in base",
)
PLAN = TopicSpec(
    "planner/plan", Plan, None, priority=Priority.INTERACTIVE_HIGH, express=True,
    description="full plan (express: sent at once, in order with planner/progress)",
)
UPDATE = TopicSpec(
    "planner/update", TrajectoryUpdate, None, priority=Priority.INTERACTIVE_HIGH,
    express=True, description="online trajectory update",
)
REVISION_ACK = TopicSpec(
    "controller/revision_ack", RevisionAck, None, priority=Priority.INTERACTIVE_HIGH,
    express=True, description="which plan revisions the controller accepted, one per plan "
    "or update it handled (the online loop's feedback)",
)
TORQUE = TopicSpec(
    "controller/torque", JointTorqueCommand, 1000.0, priority=Priority.REAL_TIME,
    express=True, description="arm torque command per sim step",
)
FINGER_VELOCITY = TopicSpec(
    "controller/finger_velocity", FingerVelocityCommand, 50.0,
    priority=Priority.INTERACTIVE_HIGH, express=True, description="hand velocity set-points",
)
LAUNCH_PROGRESS = TopicSpec(
    "launch/progress", SyncProgress, 100.0, priority=Priority.INTERACTIVE_HIGH, express=True,
    description="deterministic lockstep: the launcher has decided on the estimates up to a "
    "stamp (issue 19)",
)
LAUNCH_HALT = TopicSpec(
    "launch/halt", SimHalt, None, priority=Priority.INTERACTIVE_HIGH,
    description="deterministic lockstep: the sim stops stepping at the episode's end "
    "(issue 19)",
)
PLANNER_PROGRESS = TopicSpec(
    "planner/progress", SyncProgress, 100.0, priority=Priority.INTERACTIVE_HIGH,
    express=True, description="deterministic lockstep: every plan and update from inputs "
    "up to a stamp is out (issue 19; the same lane as planner/update, so in order)",
)
STATUS = TopicSpec(
    "status/{service}", Status, 1.0, congestion=Congestion.DROP,
    priority=Priority.BACKGROUND, description="heartbeat of each service",
)

TOPICS: dict[str, TopicSpec] = {
    t.key: t
    for t in (
        JOINT_STATE, IMAGE, CLOCK, TRUTH, UNSAFE, CAMERA_POSE, OBJECT_POSE,
        PLAN, UPDATE, REVISION_ACK, TORQUE, FINGER_VELOCITY, LAUNCH_PROGRESS,
        LAUNCH_HALT, PLANNER_PROGRESS, STATUS,
    )
}

PLAN_REQUEST = QuerySpec(
    "planner/plan_request", PlanRequest, Plan, 60.0, description="offline plan (slow: solver)"
)
MOVE_REQUEST = QuerySpec(
    "planner/move_request", MoveRequest, Plan, 30.0,
    description="rest-to-rest joint move (4.46) to given joints",
)
VIEW_REQUEST = QuerySpec(
    "planner/view_request", ViewRequest, ViewReply, 60.0,
    description="observation view and the (4.46) move there (issue 14)",
)
STUDY_REQUEST = QuerySpec(
    "planner/study_request", StudyRequest, StudyReply, 300.0,
    description="one pose of the offline Monte-Carlo study (bench.offline_planning --workers)",
)
RESET = QuerySpec(
    "sim/reset", EpisodeResetRequest, EpisodeResetReply, 10.0, description="episode reset"
)

def reliable(topic: TopicSpec) -> TopicSpec:
    """``topic`` delivered without loss: a publisher blocks under congestion instead of
    dropping (the deterministic lockstep, where every message must arrive)."""
    return replace(topic, congestion=Congestion.BLOCK)


#: a query's reply in a message recording: the key of its request + this suffix
QUERY_REPLY_SUFFIX = "/reply"

QUERIES: dict[str, QuerySpec] = {q.key: q for q in (PLAN_REQUEST, MOVE_REQUEST, VIEW_REQUEST,
                                                    STUDY_REQUEST,
                                                    RESET)}
