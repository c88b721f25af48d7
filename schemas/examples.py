"""One valid example instance of every message, for docs, tests and mocked peers."""

from __future__ import annotations

import numpy as np

from schemas.image import CameraImage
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
    ObservationView,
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
from schemas.robot import Clock, FingerVelocityCommand, JointState, JointTorqueCommand
from schemas.system import EpisodeResetReply, EpisodeResetRequest, SimHalt, Status, SyncProgress
from schemas.types import Pose

_POSE = Pose(position=[0.6, 0.0, 0.3], quat_wxyz=[1.0, 0.0, 0.0, 0.0])
_Q0 = [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0]


def _segment(name: str = "approach", dim: int = 7) -> BSplineSegment:
    n_ctrl, degree = 5, 3
    knots = [0.0] * (degree + 1) + [0.5] + [1.0] * (degree + 1)
    return BSplineSegment(
        name=name, t_start=0.0, duration=1.5, degree=degree, dim=dim, knots=knots,
        control_points=[[0.1 * i] * dim for i in range(n_ctrl)],
    )


def examples() -> dict[type, object]:
    """A fresh valid instance of each message type, by type."""
    image = np.zeros((4, 6, 3), dtype=np.uint8)
    image[1, 2] = (255, 128, 0)
    msgs: list[object] = [
        JointState(q=_Q0, qd=[0.0] * 7, tau_measured=[0.0] * 7, q_h=[0.0] * 7, qd_h=[0.0] * 7),
        CameraImage.from_array(image, encoding="bgr8", exposure_stamp=0.1,
                               fx=500.0, fy=500.0, cx=3.0, cy=2.0),
        CameraPoseMeasurement(status="ok", pose_obj_in_cam=_POSE, marker_ids=[0, 3],
                              reprojection_rms_px=0.4, n_points=8, image_stamp=0.1),
        ObjectPoseEstimate(pose_obj_in_base=_POSE, covariance=np.eye(6) * 1e-4,
                           age_of_last_measurement=0.02, measurement_stamp=0.1,
                           linear_velocity=[0.1, 0.0, 0.0]),
        PlanRequest(request_id="req-1", q0=_Q0, pose_obj_in_base=_POSE,
                    options=PlanOptions(start_state="a", variant="4.30", nodes=50)),
        MoveRequest(request_id="move-1", q0=_Q0, q_goal=[0.0] * 7, t_start=1.5),
        ViewRequest(request_id="view-1", q0=_Q0, t_start=2.5, pose_obj_in_base=_POSE,
                    rough=True, q_taken=[_Q0], reason="one marker only"),
        StudyRequest(request_id="study-1", seed=17, start_state="b", variant="thesis",
                     printed=False),
        StudyReply(request_id="study-1", row_json='{"seed": 17, "verified": true}'),
        ViewReply(plan=Plan(revision=2, request_id="view-1", segments=[_segment("retreat")]),
                  view=ObservationView(q_goal=[0.1] * 7, pose_cam_in_base=_POSE,
                                       target_in_base=[0.7, 0.0, 0.25], source="pose",
                                       markers_expected=[1, 2, 3], translation_std=0.001,
                                       rotation_std=0.01, move_time_bound_s=1.2,
                                       distance_m=0.55, elevation_deg=65.0,
                                       azimuth_deg=-20.0, roll_deg=0.0)),
        Plan(revision=1, request_id="req-1",
             segments=[_segment("approach"), _segment("fingers", dim=7)],
             solver_stats=[SolverStats(problem="4.30", success=True, status="Solve_Succeeded",
                                       iterations=19, build_time_s=6.6, solve_time_s=0.75,
                                       objective=1.5)],
             grasp=GraspInfo(phi_g=0.3, q_G=[0.0, -0.5, 0.5, 0.0])),
        TrajectoryUpdate(base_revision=1, revision=2, valid_from=0.5,
                         segments=[_segment("grasp")]),
        RevisionAck(handled=3, result="rejected", reason="stale", accepted=2, active=2,
                    seen=3),
        JointTorqueCommand(tau=[0.0, 10.0, 0.0, -5.0, 0.0, 1.0, 0.0], step=42),
        FingerVelocityCommand(qd_h=[0.1] * 7),
        Clock(t=0.042, step=42, mode="lockstep"),
        Status(service="vision", state="ok", message="", counters={"images": 3}),
        GroundTruth(pose_obj_in_base=_POSE, pose_cam_in_base=_POSE,
                    contacts=[Contact(link="sdh_finger_12", body="object", normal_force=2.5,
                                      position=[0.6, 0.01, 0.3])]),
        UnsafeEvent(kind="torque_saturation", t_sim=5.12, where="joint 2", value=320.0,
                    limit=320.0),
        EpisodeResetRequest(start_state="b", seed=7),
        EpisodeResetReply(ok=True, message="reset to b"),
        SyncProgress(service="planner", episode=1, stamp=2.31),
        SimHalt(episode=2, t_halt=12.3),
    ]
    return {type(m): m for m in msgs}
