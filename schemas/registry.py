"""Every message type of the contract, by its wire name."""

from __future__ import annotations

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
from schemas.types import WireModel

#: A message is a JSON-carried model or a camera image (JSON header + raw bytes).
Message = WireModel | CameraImage

MESSAGE_TYPES: dict[str, type] = {
    cls.__name__: cls
    for cls in (
        JointState,
        CameraImage,
        CameraPoseMeasurement,
        ObjectPoseEstimate,
        PlanRequest,
        MoveRequest,
        ViewRequest,
        ViewReply,
        StudyRequest,
        StudyReply,
        Plan,
        TrajectoryUpdate,
        RevisionAck,
        JointTorqueCommand,
        FingerVelocityCommand,
        Clock,
        Status,
        GroundTruth,
        UnsafeEvent,
        EpisodeResetRequest,
        EpisodeResetReply,
        SyncProgress,
        SimHalt,
    )
}


def type_name(cls: type) -> str:
    """Wire name of a registered message class; raises KeyError if not registered."""
    name = cls.__name__
    if MESSAGE_TYPES.get(name) is not cls:
        raise KeyError(f"{cls!r} is not a registered message type")
    return name
