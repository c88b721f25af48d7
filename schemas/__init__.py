"""The wire contract of dyngrasp: message models, topic registry, encode / decode."""

from schemas.envelope import SCHEMA_VERSION, Envelope
from schemas.errors import DecodeError, EncodeError, SchemaError
from schemas.image import CameraImage, ImageHeader
from schemas.perception import (
    CameraPoseMeasurement,
    Contact,
    GroundTruth,
    ObjectPoseEstimate,
    UnsafeEvent,
)
from schemas.planning import (
    BSplineSegment,
    GraspInfo,
    MoveRequest,
    Plan,
    PlanOptions,
    PlanRequest,
    RevisionAck,
    SolverStats,
    StudyReply,
    StudyRequest,
    TrajectoryUpdate,
    ViewReply,
    ViewRequest,
)
from schemas.registry import MESSAGE_TYPES
from schemas.robot import Clock, FingerVelocityCommand, JointState, JointTorqueCommand
from schemas.system import EpisodeResetReply, EpisodeResetRequest, SimHalt, Status, SyncProgress
from schemas.types import Pose
from schemas.wire import decode, encode

__all__ = [
    "BSplineSegment", "CameraImage", "CameraPoseMeasurement", "Clock", "Contact",
    "DecodeError", "EncodeError", "Envelope", "EpisodeResetReply", "EpisodeResetRequest",
    "FingerVelocityCommand", "GraspInfo", "GroundTruth", "ImageHeader", "JointState",
    "JointTorqueCommand", "MESSAGE_TYPES", "MoveRequest", "ObjectPoseEstimate", "Plan",
    "PlanOptions", "PlanRequest",
    "RevisionAck", "Pose", "SCHEMA_VERSION", "SchemaError", "SolverStats", "Status",
    "SimHalt", "StudyReply", "StudyRequest", "SyncProgress",
    "TrajectoryUpdate", "UnsafeEvent", "ViewReply", "ViewRequest", "decode", "encode",
]
