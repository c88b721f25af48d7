"""Tests of the wire contract: models, framing, registry and JSON Schema export."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from schemas import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    BSplineSegment,
    CameraImage,
    CameraPoseMeasurement,
    Clock,
    Contact,
    DecodeError,
    EncodeError,
    EpisodeResetReply,
    EpisodeResetRequest,
    FingerVelocityCommand,
    GraspInfo,
    GroundTruth,
    JointState,
    JointTorqueCommand,
    MoveRequest,
    ObjectPoseEstimate,
    Plan,
    PlanOptions,
    PlanRequest,
    Pose,
    RevisionAck,
    SchemaError,
    SimHalt,
    SolverStats,
    Status,
    StudyReply,
    StudyRequest,
    SyncProgress,
    TrajectoryUpdate,
    UnsafeEvent,
    ViewReply,
    ViewRequest,
    decode,
    encode,
    topics,
    wire,
)
from schemas.envelope import Envelope
from schemas.examples import examples
from schemas.image import ENCODING_CHANNELS
from schemas.perception import UNSAFE_KINDS
from schemas.planning import ObservationView, PlanFailure
from schemas.wire import PREFIX

ROOT = Path(__file__).resolve().parents[1]

# ---------------------------------------------------------------- strategies

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
small = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
nonneg = st.floats(min_value=0.0, max_value=1e6, allow_nan=False)
positive = st.floats(min_value=1e-6, max_value=1e6, allow_nan=False)
name = st.text(min_size=1, max_size=20)


def vec(n: int) -> st.SearchStrategy[list[float]]:
    return st.lists(finite, min_size=n, max_size=n)


@st.composite
def quats(draw: st.DrawFn) -> list[float]:
    q = draw(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
        lambda v: math.sqrt(sum(c * c for c in v)) > 0.1))
    n = math.sqrt(sum(c * c for c in q))
    return [c / n for c in q]


poses = st.builds(Pose, position=vec(3), quat_wxyz=quats())


@st.composite
def segments(draw: st.DrawFn) -> BSplineSegment:
    degree = draw(st.integers(1, 5))
    dim = draw(st.integers(1, 8))
    n_ctrl = draw(st.integers(degree + 1, degree + 6))
    knots = sorted(draw(st.lists(small, min_size=n_ctrl + degree + 1,
                                 max_size=n_ctrl + degree + 1)))
    ctrl = draw(st.lists(vec(dim), min_size=n_ctrl, max_size=n_ctrl))
    return BSplineSegment(
        name=draw(st.sampled_from(["approach", "grasp", "retreat", "fingers"])),
        t_start=draw(small), duration=draw(positive), degree=degree, dim=dim,
        knots=knots, control_points=ctrl,
    )


@st.composite
def covariances(draw: st.DrawFn) -> list[float]:
    a = np.array(draw(st.lists(small, min_size=36, max_size=36))).reshape(6, 6)
    return ((a + a.T) / 2.0).ravel().tolist()


@st.composite
def images(draw: st.DrawFn) -> CameraImage:
    encoding = draw(st.sampled_from(sorted(ENCODING_CHANNELS)))
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    c = ENCODING_CHANNELS[encoding]
    raw = draw(st.binary(min_size=h * w * c, max_size=h * w * c))
    pixels = np.frombuffer(raw, dtype=np.uint8).reshape(h, w, c)
    return CameraImage.from_array(pixels, encoding=encoding, exposure_stamp=draw(small),
                                  fx=draw(positive), fy=draw(positive), cx=draw(small),
                                  cy=draw(small))


@st.composite
def camera_poses(draw: st.DrawFn) -> CameraPoseMeasurement:
    if draw(st.booleans()):
        return CameraPoseMeasurement(
            status="ok", pose_obj_in_cam=draw(poses),
            marker_ids=draw(st.lists(st.integers(0, 1000), max_size=5)),
            reprojection_rms_px=draw(nonneg), n_points=draw(st.integers(0, 100)),
            image_stamp=draw(small))
    if draw(st.booleans()):
        return CameraPoseMeasurement(
            status="rough", pose_obj_in_cam=draw(poses),
            alternatives=draw(st.lists(poses, max_size=2)), image_stamp=draw(small))
    return CameraPoseMeasurement(status="no_detection", image_stamp=draw(small))


@st.composite
def view_replies(draw: st.DrawFn) -> ViewReply:
    plan = Plan(revision=draw(st.integers(0, 1000)), request_id=draw(name),
                segments=draw(st.lists(segments(), min_size=1, max_size=1)))
    if draw(st.booleans()):
        return ViewReply(plan=plan.model_copy(update={
            "segments": [], "failure": PlanFailure(problem="view", reason="no view")}))
    view = ObservationView(
        q_goal=draw(vec(7)), pose_cam_in_base=draw(poses), target_in_base=draw(vec(3)),
        source=draw(st.sampled_from(["pose", "search"])),
        markers_expected=draw(st.lists(st.integers(0, 10), max_size=3)),
        translation_std=draw(st.none() | nonneg), rotation_std=draw(st.none() | nonneg),
        covers=draw(st.integers(0, 50)), move_time_bound_s=draw(nonneg),
        distance_m=draw(nonneg), elevation_deg=draw(finite), azimuth_deg=draw(finite),
        roll_deg=draw(finite))
    return ViewReply(plan=plan, view=view)


@st.composite
def resets(draw: st.DrawFn) -> EpisodeResetRequest:
    named = draw(st.booleans())
    return EpisodeResetRequest(
        start_state=draw(st.sampled_from(["a", "b"])) if named else None,
        q0=None if named else draw(vec(7)),
        pose_obj_in_base=draw(st.none() | poses),
        seed=draw(st.none() | st.integers(-(2**31), 2**31)))


@st.composite
def updates(draw: st.DrawFn) -> TrajectoryUpdate:
    base = draw(st.integers(0, 1000))
    return TrajectoryUpdate(base_revision=base, revision=base + draw(st.integers(1, 5)),
                            valid_from=draw(small),
                            segments=draw(st.lists(segments(), min_size=1, max_size=3)))


@st.composite
def revision_acks(draw: st.DrawFn) -> RevisionAck:
    revision = st.none() | st.integers(0, 10**6)
    result = draw(st.sampled_from(["accepted", "rejected", "report"]))
    return RevisionAck(result=result,
                       handled=None if result == "report" else draw(st.integers(0, 10**6)),
                       reason=draw(st.text(max_size=20)), accepted=draw(revision),
                       active=draw(revision), seen=draw(revision))


STRATEGIES: dict[type, st.SearchStrategy] = {
    JointState: st.builds(JointState, q=vec(7), qd=vec(7), tau_measured=vec(7),
                          q_h=vec(7), qd_h=vec(7)),
    CameraImage: images(),
    CameraPoseMeasurement: camera_poses(),
    ObjectPoseEstimate: st.builds(
        ObjectPoseEstimate, pose_obj_in_base=poses, covariance=covariances(),
        age_of_last_measurement=nonneg, measurement_stamp=st.none() | finite,
        linear_velocity=st.none() | vec(3),
        angular_velocity=st.none() | vec(3)),
    PlanRequest: st.builds(
        PlanRequest, request_id=name, q0=vec(7), pose_obj_in_base=poses,
        options=st.builds(PlanOptions, start_state=st.none() | name, variant=name,
                          nodes=st.integers(2, 500))),
    MoveRequest: st.builds(MoveRequest, request_id=name, q0=vec(7), q_goal=vec(7),
                           t_start=finite),
    ViewRequest: st.builds(ViewRequest, request_id=name, q0=vec(7), t_start=finite,
                           pose_obj_in_base=st.none() | poses, rough=st.booleans(),
                           q_taken=st.lists(vec(7), max_size=3), reason=st.text(max_size=20)),
    ViewReply: view_replies(),
    StudyRequest: st.builds(StudyRequest, request_id=name, seed=st.integers(0, 10**6),
                            start_state=st.sampled_from(["a", "b"]),
                            variant=st.sampled_from(["default", "thesis", "thesis-literal",
                                                     "thesis-robot"]),
                            printed=st.booleans(), warm_up=st.booleans()),
    StudyReply: st.builds(StudyReply, request_id=name, row_json=st.text(max_size=40),
                          error=st.text(max_size=20)),
    Plan: st.builds(
        Plan, revision=st.integers(0, 10**6), request_id=st.text(max_size=10),
        segments=st.lists(segments(), max_size=4),
        solver_stats=st.lists(st.builds(
            SolverStats, problem=name, success=st.booleans(), status=st.text(max_size=20),
            iterations=st.integers(0, 10**6), build_time_s=nonneg, solve_time_s=nonneg,
            objective=st.none() | finite), max_size=3),
        grasp=st.none() | st.builds(GraspInfo, phi_g=finite, q_G=vec(4))),
    TrajectoryUpdate: updates(),
    RevisionAck: revision_acks(),
    JointTorqueCommand: st.builds(JointTorqueCommand, tau=vec(7),
                                  step=st.integers(0, 2**62)),
    FingerVelocityCommand: st.builds(FingerVelocityCommand, qd_h=vec(7)),
    Clock: st.builds(Clock, t=finite, step=st.integers(0, 2**62),
                     mode=st.sampled_from(["lockstep", "realtime"])),
    Status: st.builds(
        Status, service=name, state=st.sampled_from(
            ["starting", "ok", "degraded", "error", "stopping"]),
        message=st.text(max_size=50),
        counters=st.dictionaries(st.text(max_size=10), st.integers(-(2**62), 2**62),
                                 max_size=5)),
    GroundTruth: st.builds(
        GroundTruth, pose_obj_in_base=poses, pose_cam_in_base=poses,
        contacts=st.lists(st.builds(Contact, link=name, body=name, normal_force=nonneg,
                                    position=vec(3)), max_size=4)),
    UnsafeEvent: st.builds(UnsafeEvent, kind=st.sampled_from(UNSAFE_KINDS),
                           t_sim=nonneg, where=name, value=finite, limit=finite,
                           episode=st.integers(0, 2**40)),
    EpisodeResetRequest: resets(),
    EpisodeResetReply: st.builds(EpisodeResetReply, ok=st.booleans(),
                                 message=st.text(max_size=50), episode=st.integers(0, 2**40)),
    SyncProgress: st.builds(SyncProgress, service=name, episode=st.integers(0, 2**40),
                            stamp=finite, final=st.booleans()),
    SimHalt: st.builds(SimHalt, episode=st.integers(0, 2**40), t_halt=finite),
}

envelopes = st.fixed_dictionaries({
    "stamp": finite, "seq": st.integers(0, 2**62),
    "source": st.text(min_size=1, max_size=30), "valid": st.booleans(),
})


def frame(msg: object, **env: object) -> bytes:
    fields = {"stamp": 1.0, "seq": 0, "source": "test", "valid": True} | env
    return encode(msg, **fields)  # type: ignore[arg-type]


def js_frame() -> bytes:
    return frame(examples()[JointState])


def replace_header(data: bytes, header: bytes) -> bytes:
    """Rebuild a frame with another JSON header (same type name, no blob)."""
    magic, fv, tlen, sv, _ = PREFIX.unpack_from(data)
    name_bytes = data[PREFIX.size:PREFIX.size + tlen]
    return PREFIX.pack(magic, fv, tlen, sv, len(header)) + name_bytes + header


def header_of(data: bytes) -> dict:
    _, _, tlen, _, hlen = PREFIX.unpack_from(data)
    start = PREFIX.size + tlen
    return json.loads(data[start:start + hlen])


# ---------------------------------------------------------------- round trips


def test_every_message_type_has_a_strategy_and_an_example() -> None:
    """The tests cover every registered message type."""
    assert set(STRATEGIES) == set(MESSAGE_TYPES.values())
    assert set(examples()) == set(MESSAGE_TYPES.values())


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_round_trip(cls: type, data: st.DataObject) -> None:
    """decode(encode(m)) returns the same message and envelope, for any valid message."""
    msg = data.draw(STRATEGIES[cls])
    env = data.draw(envelopes)
    got_env, got = decode(encode(msg, **env), cls)
    assert type(got) is cls
    assert got == msg
    assert got_env.model_dump() == {"schema_version": SCHEMA_VERSION, **env}


@given(data=st.data())
@settings(max_examples=30, deadline=None)
def test_decode_without_expected_type(data: st.DataObject) -> None:
    """decode(data) without a type returns the registered type of the frame."""
    cls = data.draw(st.sampled_from(list(STRATEGIES)))
    msg = data.draw(STRATEGIES[cls])
    _, got = decode(frame(msg))
    assert type(got) is cls and got == msg


def test_image_decodes_to_a_zero_copy_view() -> None:
    """A decoded image is an (H, W, C) uint8 read-only view into the received bytes."""
    pixels = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    img = CameraImage.from_array(pixels, encoding="bgr8", exposure_stamp=0.5,
                                 fx=100.0, fy=100.0, cx=32.0, cy=24.0)
    data = frame(img)
    _, got = decode(data, CameraImage)
    assert got.pixels.shape == (48, 64, 3) and got.pixels.dtype == np.uint8
    assert np.array_equal(got.pixels, pixels)
    assert not got.pixels.flags.writeable
    assert not got.pixels.flags.owndata  # a view, not a copy
    assert got.header.frame_id == "opencv" and got.header.exposure_stamp == 0.5


def test_image_wire_carries_no_json_pixels() -> None:
    """The pixels follow the JSON header as raw bytes: the frame is pixels + a small header."""
    pixels = np.full((100, 100, 3), 7, dtype=np.uint8)
    img = CameraImage.from_array(pixels, encoding="rgb8", exposure_stamp=0.0,
                                 fx=1.0, fy=1.0, cx=0.0, cy=0.0)
    data = frame(img)
    assert data.endswith(pixels.tobytes())
    assert len(data) - pixels.nbytes < 512
    assert set(header_of(data)["msg"]) >= {"width", "height", "channels", "encoding",
                                           "exposure_stamp", "fx", "fy", "cx", "cy"}


def test_numpy_inputs_are_accepted() -> None:
    """Vectors and the covariance may be given as numpy arrays (nested 6x6 too)."""
    js = JointState(q=np.arange(7.0), qd=np.zeros(7), tau_measured=np.ones(7),
                    q_h=np.zeros(7), qd_h=np.zeros(7))
    assert js.q == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    est = examples()[ObjectPoseEstimate]
    assert len(est.covariance) == 36
    assert np.array_equal(est.covariance_matrix(), np.eye(6) * 1e-4)


# ---------------------------------------------------------------- model validation


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_constructor_rejects_non_finite(bad: float) -> None:
    """NaN and infinities are rejected in vectors and scalars."""
    with pytest.raises(ValidationError):
        JointTorqueCommand(tau=[0.0] * 6 + [bad], step=0)
    with pytest.raises(ValidationError):
        Clock(t=bad, step=0, mode="lockstep")


@pytest.mark.parametrize("n", [0, 6, 8])
def test_constructor_rejects_wrong_vector_length(n: int) -> None:
    """A 7-vector must have exactly 7 entries."""
    with pytest.raises(ValidationError):
        FingerVelocityCommand(qd_h=[0.0] * n)


@pytest.mark.parametrize("kwargs, fragment", [
    ({"quat_wxyz": [1.0, 1.0, 0.0, 0.0]}, "unit norm"),
    ({"quat_wxyz": [1.0, 0.0, 0.0]}, "at least 4"),
])
def test_pose_validation(kwargs: dict, fragment: str) -> None:
    """Quaternions must be unit 4-vectors."""
    with pytest.raises(ValidationError, match=fragment):
        Pose(position=[0.0, 0.0, 0.0], **kwargs)


def test_cross_field_rules() -> None:
    """Models reject inconsistent combinations of fields."""
    pose = examples()[GroundTruth].pose_obj_in_base
    with pytest.raises(ValidationError, match="requires pose"):
        CameraPoseMeasurement(status="ok", image_stamp=0.0)
    with pytest.raises(ValidationError, match="must not carry"):
        CameraPoseMeasurement(status="no_detection", pose_obj_in_cam=pose, image_stamp=0.0)
    asym = np.eye(6)
    asym[0, 1] = 0.5
    with pytest.raises(ValidationError, match="symmetric"):
        ObjectPoseEstimate(pose_obj_in_base=pose, covariance=asym, age_of_last_measurement=0.0)
    with pytest.raises(ValidationError, match="36"):
        ObjectPoseEstimate(pose_obj_in_base=pose, covariance=[0.0] * 35,
                           age_of_last_measurement=0.0)
    moving = {"pose_obj_in_base": pose, "covariance": np.eye(6), "age_of_last_measurement": 0.0,
              "linear_velocity": [0.03, 0.0, 0.0], "angular_velocity": [0.0] * 3,
              "motion_covariance": np.eye(12)}
    row = [0.0] * 12 + [0.01]
    assert ObjectPoseEstimate(**moving, turn_rate=0.12, turn_covariance=row).turn_rate == 0.12
    with pytest.raises(ValidationError, match="go together"):
        ObjectPoseEstimate(**moving, turn_rate=0.12)
    with pytest.raises(ValidationError, match="go together"):
        ObjectPoseEstimate(**moving, turn_covariance=row)
    with pytest.raises(ValidationError, match="variance"):
        ObjectPoseEstimate(**moving, turn_rate=0.12, turn_covariance=[0.0] * 12 + [-1.0])
    with pytest.raises(ValidationError, match="with motion_covariance"):
        ObjectPoseEstimate(**{**moving, "motion_covariance": None}, turn_rate=0.1,
                           turn_covariance=row)
    with pytest.raises(ValidationError, match="13"):
        ObjectPoseEstimate(**moving, turn_rate=0.12, turn_covariance=row[:12])
    seg = examples()[Plan].segments[0].model_dump()
    with pytest.raises(ValidationError, match="len\\(knots\\)"):
        BSplineSegment(**{**seg, "knots": seg["knots"][:-1]})
    with pytest.raises(ValidationError, match="non-decreasing"):
        BSplineSegment(**{**seg, "knots": list(reversed(seg["knots"]))})
    with pytest.raises(ValidationError, match="dim"):
        BSplineSegment(**{**seg, "dim": 6})
    upd = examples()[TrajectoryUpdate].model_dump()
    with pytest.raises(ValidationError, match="greater than base_revision"):
        TrajectoryUpdate(**{**upd, "revision": upd["base_revision"]})
    with pytest.raises(ValidationError, match="exactly one"):
        EpisodeResetRequest(start_state="a", q0=[0.0] * 7)
    with pytest.raises(ValidationError, match="exactly one"):
        EpisodeResetRequest()
    with pytest.raises(ValueError, match="pixels shape"):
        CameraImage(header=examples()[CameraImage].header, pixels=np.zeros((4, 6, 1), np.uint8))
    with pytest.raises(ValidationError, match="channels"):
        examples()[CameraImage].header.model_validate(
            {**examples()[CameraImage].header.model_dump(), "channels": 1})


def test_unknown_fields_are_rejected() -> None:
    """The contract is closed: an unknown field is an error, not silently ignored."""
    with pytest.raises(ValidationError):
        Status(service="x", state="ok", extra_field=1)  # type: ignore[call-arg]


# ---------------------------------------------------------------- encode errors


def test_encode_rejects_bad_input() -> None:
    """encode raises EncodeError for unregistered types and invalid envelope fields."""
    js = examples()[JointState]
    with pytest.raises(EncodeError):
        frame(Pose(position=[0, 0, 0], quat_wxyz=[1, 0, 0, 0]))
    with pytest.raises(EncodeError):
        frame({"q": [0.0] * 7})
    for env in ({"stamp": float("nan")}, {"seq": -1}, {"source": ""}, {"valid": 1},
                {"stamp": "1.0"}):
        with pytest.raises(EncodeError):
            frame(js, **env)
    assert issubclass(EncodeError, SchemaError) and issubclass(DecodeError, SchemaError)


# ---------------------------------------------------------------- malformed input


def reason_of(data: object, expected: type | None = JointState) -> str:
    with pytest.raises(DecodeError) as info:
        decode(data, expected)
    return info.value.reason


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_decode_error(data: bytes) -> None:
    """Arbitrary bytes never raise anything but DecodeError (decode lets other errors
    through, so this can fail)."""
    for expected in (None, JointState, CameraImage):
        try:
            decode(data, expected)
        except DecodeError:
            pass


@settings(max_examples=100, deadline=None, derandomize=True)
@given(data=st.data())
def test_truncated_frames_raise_decode_error(data: st.DataObject) -> None:
    """Every strict prefix of a valid frame is rejected with DecodeError."""
    cls = data.draw(st.sampled_from(list(MESSAGE_TYPES.values())))
    raw = frame(examples()[cls])
    cut = data.draw(st.integers(0, len(raw) - 1))
    with pytest.raises(DecodeError):
        decode(raw[:cut], cls)


def test_specific_malformations_have_specific_reasons() -> None:
    """Each kind of bad frame raises DecodeError with its own reason."""
    raw = js_frame()
    assert reason_of(b"XXXX" + raw[4:]) == "magic"
    assert reason_of(raw[:4] + b"\x09" + raw[5:]) == "frame_version"
    bumped = raw[:6] + struct.pack("<H", SCHEMA_VERSION + 1) + raw[8:]
    assert reason_of(bumped) == "schema_version"
    assert reason_of(raw, Clock) == "wrong_type"
    assert reason_of(raw + b"\x00") == "invalid"
    assert reason_of(raw[:PREFIX.size - 1]) == "truncated"
    assert reason_of("not bytes") == "not_bytes"
    assert reason_of(None) == "not_bytes"
    assert reason_of(12) == "not_bytes"
    renamed = PREFIX.pack(b"DGRP", 1, 5, SCHEMA_VERSION, 2) + b"Bogus{}"
    assert reason_of(renamed, None) == "unknown_type"
    assert reason_of(replace_header(raw, b"{not json"), JointState) == "invalid"


def test_decode_accepts_bytes_like() -> None:
    """bytearray and memoryview decode like bytes."""
    raw = js_frame()
    for data in (bytearray(raw), memoryview(raw)):
        assert decode(data, JointState)[1] == examples()[JointState]


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_on_the_wire_is_rejected(token: str) -> None:
    """NaN / infinity inside the JSON header is a DecodeError, not a NaN field."""
    raw = js_frame()
    hdr = header_of(raw)
    text = json.dumps(hdr, separators=(",", ":"))
    first = json.dumps(hdr["msg"]["q"][0])
    bad = text.replace(f'"q":[{first}', f'"q":[{token}', 1).encode()
    assert bad != text.encode()
    assert reason_of(replace_header(raw, bad)) == "invalid"
    stamp_bad = text.replace(f'"stamp":{json.dumps(hdr["stamp"])}', f'"stamp":{token}')
    assert reason_of(replace_header(raw, stamp_bad.encode())) == "invalid"


@pytest.mark.parametrize("n", [6, 8])
def test_wrong_vector_length_on_the_wire_is_rejected(n: int) -> None:
    """A 6- or 8-vector where 7 are due is a DecodeError."""
    raw = js_frame()
    hdr = header_of(raw)
    hdr["msg"]["qd"] = [0.0] * n
    assert reason_of(replace_header(raw, json.dumps(hdr).encode())) == "invalid"


def test_wrong_envelope_on_the_wire_is_rejected() -> None:
    """Missing or ill-typed envelope fields are a DecodeError."""
    raw = js_frame()
    for mutate in (lambda h: h.pop("seq"), lambda h: h.update(seq=-1),
                   lambda h: h.update(valid="yes"), lambda h: h.update(source=""),
                   lambda h: h.update(extra=1), lambda h: h.pop("msg")):
        hdr = header_of(raw)
        mutate(hdr)
        assert reason_of(replace_header(raw, json.dumps(hdr).encode())) == "invalid"


def test_image_blob_length_must_match_header() -> None:
    """An image frame whose pixel bytes do not match width*height*channels is rejected."""
    raw = frame(examples()[CameraImage])
    assert reason_of(raw[:-1], CameraImage) == "invalid"
    assert reason_of(raw + b"\x00", CameraImage) == "invalid"


# ---------------------------------------------------------------- deterministic fuzzing
#
# Every case of the fuzz tests below is reproducible from the (seed, case) pair printed
# in the test id and in every assertion message: ``fuzz_case(cls, seed, case)`` rebuilds
# the mutated frame.

FUZZ_ENV = {"stamp": 12.5, "seq": 7, "source": "fuzz-\u00e9", "valid": False}
NONTRIVIAL_SEED = 20250611  # the random values of the non-trivial messages
FUZZ_CASES = 400  # mutated frames per message type
MUTATIONS = ("bit_flip", "truncate", "insert", "insert_json", "field_value")
#: bytes "insert_json" draws from: whitespace, JSON punctuation, digits, letters
JSON_BYTES = b' \t\n\r{}[]:,"\\-+.eE0123456789tfnulrsaxyz'
#: what "field_value" puts in place of a JSON value (None: the key is removed)
FIELD_VALUES: tuple[object, ...] = (0, 1, -1, 0.5, -2.5, 1e308, -1e308, 2**63, 2**70, "",
                                    "ok", "a\u00e9", True, False, [], [0.0], {}, "__drop__")


def _fuzz_seed(cls: type) -> int:
    """The fixed seed of one message type's fuzz cases (stable across runs)."""
    return zlib.crc32(cls.__name__.encode())


def _rvec(rng: np.random.Generator, n: int, scale: float = 1.0) -> list[float]:
    return rng.uniform(-scale, scale, n).tolist()


def _rpose(rng: np.random.Generator) -> Pose:
    q = rng.normal(size=4)
    return Pose(position=_rvec(rng, 3), quat_wxyz=(q / np.linalg.norm(q)).tolist())


def _rsegment(rng: np.random.Generator, name: str, dim: int) -> BSplineSegment:
    degree, n_ctrl = 3, 6
    return BSplineSegment(
        name=name, t_start=float(rng.uniform(0.0, 5.0)), duration=float(rng.uniform(0.1, 3.0)),
        degree=degree, dim=dim, knots=np.sort(rng.uniform(0.0, 1.0, n_ctrl + degree + 1)).tolist(),
        control_points=rng.normal(size=(n_ctrl, dim)).tolist())


def _rstats(rng: np.random.Generator, problem: str) -> SolverStats:
    return SolverStats(problem=problem, success=False, status="Maximum_Iterations_Exceeded",
                       iterations=int(rng.integers(1, 3000)), build_time_s=float(rng.uniform()),
                       solve_time_s=float(rng.uniform()), objective=float(rng.normal()))


def nontrivial_messages(seed: int = NONTRIVIAL_SEED) -> dict[type, object]:
    """One message of every type with random, non-default values in every field (a
    field left at its default is named in :data:`LEFT_AT_DEFAULT`)."""
    rng = np.random.default_rng(seed)
    cov = rng.normal(size=(6, 6))
    # the fields of issue 17 from a stream of their own (the others' values stay)
    rng17 = np.random.default_rng([seed, 17])
    cov12 = rng17.normal(size=(12, 12))
    # the constant turn's fields (a stream of their own as well): the last row of a
    # 13x13 covariance
    rng_turn = np.random.default_rng([seed, 17, 13])
    cov13 = rng_turn.normal(size=(13, 13))
    turn_row = (cov13 @ cov13.T)[12].tolist()
    msgs: list[object] = [
        JointState(q=_rvec(rng, 7, 3.0), qd=_rvec(rng, 7), tau_measured=_rvec(rng, 7, 200.0),
                   q_h=_rvec(rng, 7), qd_h=_rvec(rng, 7), episode=3, frames_released=17),
        CameraImage.from_array(rng.integers(0, 256, (5, 7, 4), dtype=np.uint8),
                               encoding="bgra8", exposure_stamp=float(rng.uniform(0, 9)),
                               fx=612.25, fy=611.5, cx=float(rng.normal()), cy=-1.75,
                               episode=2, frame_index=9, release_stamp=9.125),
        CameraPoseMeasurement(status="rough", pose_obj_in_cam=_rpose(rng),
                              alternatives=[_rpose(rng)], marker_ids=[3, 17, 250],
                              reprojection_rms_px=0.73, n_points=12, image_stamp=3.21,
                              episode=4, frame_index=33, release_stamp=3.25),
        ObjectPoseEstimate(pose_obj_in_base=_rpose(rng), covariance=cov @ cov.T,
                           age_of_last_measurement=0.125, measurement_stamp=4.5,
                           linear_velocity=_rvec(rng, 3), angular_velocity=_rvec(rng, 3),
                           rough=True, episode=7, motion_covariance=cov12 @ cov12.T,
                           turn_rate=float(rng_turn.normal()), turn_covariance=turn_row),
        PlanRequest(request_id="req-\u00e97", q0=_rvec(rng, 7), pose_obj_in_base=_rpose(rng),
                    options=PlanOptions(start_state="b", variant="4.30", nodes=73,
                                        deadline_s=12.5, latest_start_s=7.25),
                    q_goal=_rvec(rng, 7), t_start=2.25,
                    obj_linear_velocity=_rvec(rng17, 3), obj_angular_velocity=_rvec(rng17, 3),
                    pose_stamp=1.75, obj_turn_rate=0.125),
        MoveRequest(request_id="move-9", q0=_rvec(rng, 7), q_goal=_rvec(rng, 7), t_start=0.75),
        ViewRequest(request_id="view-3", q0=_rvec(rng, 7), t_start=1.25,
                    pose_obj_in_base=_rpose(rng), rough=True, q_taken=[_rvec(rng, 7)],
                    reason="one marker \u00e9"),
        StudyRequest(request_id="study-\u00e9", seed=20001, start_state="b",
                     variant="thesis-robot", printed=False, warm_up=True,
                     max_wall_time_s=60.0),
        StudyReply(request_id="study-\u00e9", row_json='{"seed": 20001}', error="IK \u00e9"),
        ViewReply(plan=Plan(revision=4, request_id="view-3",
                            segments=[_rsegment(rng, "retreat", 21)],
                            solver_stats=[_rstats(rng, "4.46")],
                            grasp=GraspInfo(phi_g=0.5, q_G=_rvec(rng, 4)),
                            margins={"torque": 0.5}),
                  view=ObservationView(q_goal=_rvec(rng, 7), pose_cam_in_base=_rpose(rng),
                                       target_in_base=_rvec(rng, 3), source="search",
                                       markers_expected=[1, 3], translation_std=0.0015,
                                       rotation_std=0.02, covers=7, move_time_bound_s=1.75,
                                       distance_m=0.6, elevation_deg=55.0,
                                       azimuth_deg=-20.0, roll_deg=20.0)),
        Plan(revision=17, request_id="req-\u00e97",
             segments=[_rsegment(rng, n, 7) for n in ("approach", "grasp", "retreat")]
             + [_rsegment(rng, "fingers", 4)],
             solver_stats=[_rstats(rng, "4.30"), _rstats(rng, "4.46")],
             grasp=GraspInfo(phi_g=float(rng.normal()), q_G=_rvec(rng, 4)),
             failure=PlanFailure(problem="4.30", reason="deadline",
                                 solver_stats=[_rstats(rng, "4.7")]),
             margins={"torque": 1.5, "velocity": -0.25}),
        TrajectoryUpdate(base_revision=17, revision=19, valid_from=1.125,
                         segments=[_rsegment(rng, "grasp", 7)], compute_wall_ms=3.75),
        RevisionAck(result="rejected", handled=19, reason="stale", accepted=17, active=16,
                    seen=19),
        JointTorqueCommand(tau=_rvec(rng, 7, 300.0), step=2**40 + 3, qd_h=_rvec(rng, 7)),
        FingerVelocityCommand(qd_h=_rvec(rng, 7)),
        Clock(t=float(rng.uniform(0, 100)), step=123457, mode="realtime", episode=5),
        Status(service="planner", state="degraded", message="holding \u2013 \u00e4\u00f6",
               counters={"requests": 3, "negative": -4, "big": 2**50}),
        GroundTruth(pose_obj_in_base=_rpose(rng), pose_cam_in_base=_rpose(rng),
                    contacts=[Contact(link="sdh_finger_12", body="object", normal_force=2.5,
                                      position=_rvec(rng, 3)),
                              Contact(link="sdh_thumb_3", body="table", normal_force=0.0,
                                      position=_rvec(rng, 3))], episode=4,
                    obj_linear_velocity=_rvec(rng17, 3), obj_angular_velocity=_rvec(rng17, 3),
                    pose_support_in_base=_rpose(rng17)),
        EpisodeResetRequest(q0=_rvec(rng, 7), pose_obj_in_base=_rpose(rng), seed=-5),
        UnsafeEvent(kind="support_collision", t_sim=7.25, where="sdh2_finger_1_distal_link",
                    value=1.0, limit=-0.5, episode=3),
        EpisodeResetReply(ok=False, message="no such start state", episode=2),
        SyncProgress(service="launch", episode=6, stamp=float(rng.uniform(0, 9)), final=True),
        SimHalt(episode=3, t_halt=float(rng.uniform(5, 15))),
    ]
    return {type(m): m for m in msgs}


#: (type, field) pairs nontrivial_messages leaves at the default, and why
LEFT_AT_DEFAULT = {(EpisodeResetRequest, "start_state")}  # exactly one of it and q0


def _same(got: object, want: object, path: str) -> None:
    """``got`` equals ``want`` field by field, with the same Python types throughout."""
    assert type(got) is type(want), f"{path}: {type(got).__name__} != {type(want).__name__}"
    if isinstance(want, CameraImage):
        _same(got.header, want.header, f"{path}.header")
        assert got.pixels.shape == want.pixels.shape and got.pixels.dtype == want.pixels.dtype
        assert np.array_equal(got.pixels, want.pixels), f"{path}.pixels differ"
    elif isinstance(want, BaseModel):
        for name in type(want).model_fields:
            _same(getattr(got, name), getattr(want, name), f"{path}.{name}")
    elif isinstance(want, (list, dict)):
        assert len(got) == len(want), f"{path}: length {len(got)} != {len(want)}"
        if isinstance(want, dict):
            assert got.keys() == want.keys(), f"{path}: keys differ"
            for k in want:
                _same(got[k], want[k], f"{path}[{k!r}]")
        else:
            for i, (a, b) in enumerate(zip(got, want, strict=True)):
                _same(a, b, f"{path}[{i}]")
    else:
        assert got == want, f"{path}: {got!r} != {want!r}"


def test_nontrivial_messages_leave_no_field_at_its_default() -> None:
    """The round-trip messages set every optional field (else a lost field would hide)."""
    msgs = nontrivial_messages()
    assert set(msgs) == set(MESSAGE_TYPES.values())
    for cls, msg in msgs.items():
        if isinstance(msg, CameraImage):
            continue
        for field, info in cls.model_fields.items():
            if info.is_required() or (cls, field) in LEFT_AT_DEFAULT:
                continue
            default = info.get_default(call_default_factory=True)
            assert getattr(msg, field) != default, f"{cls.__name__}.{field} is the default"


@pytest.mark.parametrize("cls", list(MESSAGE_TYPES.values()), ids=lambda c: c.__name__)
def test_round_trip_field_by_field(cls: type) -> None:
    """decode(encode(m)) == m field by field (values and types) for a message with
    non-trivial values in every field, and the envelope comes back as sent."""
    msg = nontrivial_messages()[cls]
    env, got = decode(encode(msg, **FUZZ_ENV), cls)
    _same(got, msg, cls.__name__)
    assert env.model_dump() == {"schema_version": SCHEMA_VERSION, **FUZZ_ENV}


def _split(data: bytes) -> tuple[bytes, bytes, bytes]:
    """(prefix + type name, JSON header, blob) of a well-formed frame."""
    _, _, tlen, _, hlen = PREFIX.unpack_from(data)
    start = PREFIX.size + tlen
    return data[:start], data[start:start + hlen], data[start + hlen:]


def _join(head: bytes, header: bytes, blob: bytes) -> bytes:
    """A frame from its parts with the header length fixed up."""
    magic, fv, tlen, sv, _ = PREFIX.unpack_from(head)
    return PREFIX.pack(magic, fv, tlen, sv, len(header)) + head[PREFIX.size:] + header + blob


def _leaves(doc: object, path: tuple = ()) -> list[tuple]:
    """Paths of every value in a parsed JSON document (containers included)."""
    out = [path] if path else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _leaves(v, (*path, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _leaves(v, (*path, i))
    return out


def _set_value(doc: dict, path: tuple, value: object) -> None:
    """Put ``value`` at ``path`` ("__drop__": remove the key or list item)."""
    parent = doc
    for p in path[:-1]:
        parent = parent[p]
    if value == "__drop__":
        del parent[path[-1]]
    else:
        parent[path[-1]] = value


def _mutate(raw: bytes, kind: str, rng: np.random.Generator) -> bytes:
    """One mutation of a valid frame (see MUTATIONS)."""
    data = bytearray(raw)
    if kind == "bit_flip":
        for _ in range(int(rng.integers(1, 4))):
            pos = int(rng.integers(len(data)))
            data[pos] ^= 1 << int(rng.integers(8))
        return bytes(data)
    if kind == "truncate":
        return bytes(data[:int(rng.integers(len(data)))])
    if kind == "insert":
        pos = int(rng.integers(len(data) + 1))
        data[pos:pos] = rng.bytes(int(rng.integers(1, 5)))
        return bytes(data)
    head, header, blob = _split(raw)
    if kind == "insert_json":
        text = bytearray(header)
        for _ in range(int(rng.integers(1, 4))):
            pos = int(rng.integers(len(text) + 1))
            text[pos:pos] = bytes([JSON_BYTES[int(rng.integers(len(JSON_BYTES)))]])
        return _join(head, bytes(text), blob)
    assert kind == "field_value", kind
    doc = json.loads(header)
    paths = _leaves(doc)
    path = paths[int(rng.integers(len(paths)))]
    value = FIELD_VALUES[int(rng.integers(len(FIELD_VALUES)))]
    if isinstance(value, float) and rng.integers(2):
        value = float(rng.normal() * 10.0 ** int(rng.integers(-3, 4)))
    _set_value(doc, path, value)
    return _join(head, json.dumps(doc, separators=(",", ":")).encode(), blob)


def fuzz_case(cls: type, seed: int, case: int) -> tuple[str, bytes, bytes]:
    """(mutation kind, original frame, mutated frame) of one fuzz case."""
    rng = np.random.default_rng([seed, case])
    msg = (examples() if case % 2 else nontrivial_messages())[cls]
    raw = encode(msg, **FUZZ_ENV)
    kind = MUTATIONS[int(rng.integers(len(MUTATIONS)))]
    return kind, raw, _mutate(raw, kind, rng)


def _carries(wire_value: object, decoded: object, path: str) -> None:
    """Every value of the frame's JSON is in the decoded message (defaults aside)."""
    if isinstance(wire_value, dict):
        assert isinstance(decoded, dict), path
        for k, v in wire_value.items():
            assert k in decoded, f"{path}.{k} dropped"
            _carries(v, decoded[k], f"{path}.{k}")
    elif isinstance(wire_value, list):
        assert isinstance(decoded, list) and len(decoded) == len(wire_value), path
        for i, (a, b) in enumerate(zip(wire_value, decoded, strict=True)):
            _carries(a, b, f"{path}[{i}]")
    else:
        assert wire_value == decoded, f"{path}: {wire_value!r} on the wire, {decoded!r} decoded"


def check_decoded(data: bytes, original: bytes, cls: type | None, where: str) -> bool:
    """A frame decodes with DecodeError, or to a message that is consistent: it survives
    encode/decode unchanged, passes its schema's validation, carries the frame's values,
    and equals the original message when the frame's content is the original's.
    Returns whether the frame decoded."""
    try:
        env, msg = decode(data, cls)
    except DecodeError:
        return False
    got_cls = type(msg)
    env2, msg2 = decode(encode(msg, stamp=env.stamp, seq=env.seq, source=env.source,
                               valid=env.valid), got_cls)
    assert msg2 == msg and env2 == env, f"{where}: re-encoding changed the message"
    _same(msg2, msg, f"{where}: re-encoded")
    assert Envelope.model_validate(env.model_dump()) == env, f"{where}: envelope"
    model = msg.header if isinstance(msg, CameraImage) else msg
    assert type(model).model_validate(model.model_dump()) == model, f"{where}: validation"
    assert type(model).model_validate_json(model.model_dump_json()) == model, where
    _, header, _ = _split(data)
    body = {**env.model_dump(exclude={"schema_version"}), "msg": model.model_dump(mode="json")}
    _carries(json.loads(header), body, f"{where}: frame")
    if data == original or _same_content(data, original):
        _, want = decode(original, cls)
        _same(msg, want, f"{where}: same content as the original")
    return True


def _same_content(data: bytes, original: bytes) -> bool:
    """Whether two well-formed frames have the same prefix, JSON document and blob."""
    (head_a, hdr_a, blob_a), (head_b, hdr_b, blob_b) = _split(data), _split(original)
    return (head_a[:5] == head_b[:5] and head_a[6:8] == head_b[6:8]
            and head_a[PREFIX.size:] == head_b[PREFIX.size:] and blob_a == blob_b
            and json.loads(hdr_a) == json.loads(hdr_b))


@pytest.mark.parametrize("cls, seed", [(c, _fuzz_seed(c)) for c in MESSAGE_TYPES.values()],
                         ids=[f"{c.__name__}-seed{_fuzz_seed(c)}" for c in MESSAGE_TYPES.values()])
def test_mutated_frames_are_rejected_or_consistent(cls: type, seed: int) -> None:
    """FUZZ_CASES mutations (bit flips, truncation, byte insertion, JSON insertion and
    field value changes) of valid frames, from the printed seed: each raises
    DecodeError or decodes to a consistent message (:func:`check_decoded`); a strict
    prefix of a frame is always rejected. Some field changes must decode (else the
    decoded branch would go untested)."""
    decoded = {k: 0 for k in MUTATIONS}
    for case in range(FUZZ_CASES):
        kind, raw, data = fuzz_case(cls, seed, case)
        where = f"{cls.__name__} seed={seed} case={case} ({kind}; fuzz_case({cls.__name__}, " \
                f"{seed}, {case}) rebuilds it)"
        if kind == "truncate":
            with pytest.raises(DecodeError):
                decode(data, cls)
            continue
        decoded[kind] += check_decoded(data, raw, cls, where)
    assert decoded["field_value"] + decoded["insert_json"] > 0, (seed, decoded)


@pytest.mark.parametrize("error", [RuntimeError, TypeError, KeyError, AttributeError])
def test_an_internal_error_is_not_turned_into_a_decode_error(
        monkeypatch: pytest.MonkeyPatch, error: type[Exception]) -> None:
    """A bug inside decode (here: the header model's validation raising a programming
    error) propagates as itself; it is not counted as a malformed frame."""
    class Broken:
        @staticmethod
        def model_validate_json(_data: bytes) -> None:
            raise error("bug in a validator")

    data = js_frame()
    monkeypatch.setattr(wire, "_body_model", lambda _cls: Broken)
    with pytest.raises(error, match="bug in a validator"):
        decode(data, JointState)


@pytest.mark.parametrize("error", [ValueError, OverflowError, struct.error])
def test_bad_data_below_the_explicit_checks_is_a_decode_error(
        monkeypatch: pytest.MonkeyPatch, error: type[Exception]) -> None:
    """What bad data raises below the explicit checks (a ValueError, an overflow, a
    struct error) is a DecodeError with reason ``invalid``."""
    class Rejecting:
        @staticmethod
        def model_validate_json(_data: bytes) -> None:
            raise error("bad value")

    data = js_frame()
    monkeypatch.setattr(wire, "_body_model", lambda _cls: Rejecting)
    assert reason_of(data) == "invalid"


# ---------------------------------------------------------------- registry


def test_a_revision_ack_names_what_it_handled_unless_it_is_a_report() -> None:
    assert RevisionAck(result="report", accepted=3).handled is None
    with pytest.raises(ValueError, match="handled"):
        RevisionAck(result="accepted")
    with pytest.raises(ValueError, match="handled"):
        RevisionAck(result="report", handled=4)


def test_topic_registry_is_consistent() -> None:
    """Every topic carries a registered type; keys are unique; QoS follows the contract."""
    assert len(topics.TOPICS) == 16
    for spec in topics.TOPICS.values():
        assert MESSAGE_TYPES[spec.msg_type.__name__] is spec.msg_type
        assert spec.rate_hz is None or spec.rate_hz > 0
    must_not_drop = (topics.IMAGE, topics.PLAN, topics.UPDATE, topics.REVISION_ACK, topics.TORQUE,
                     topics.UNSAFE,
                     topics.FINGER_VELOCITY, topics.CAMERA_POSE, topics.LAUNCH_PROGRESS,
                     topics.PLANNER_PROGRESS, topics.LAUNCH_HALT)
    for spec in must_not_drop:
        assert spec.congestion is topics.Congestion.BLOCK, spec.key
    # issue 19: a progress message overtakes no plan or update of its stage (one lane)
    for spec in (topics.PLAN, topics.UPDATE, topics.PLANNER_PROGRESS):
        assert spec.priority is topics.Priority.INTERACTIVE_HIGH and spec.express, spec.key
    assert topics.JOINT_STATE.rate_hz == 1000.0 and topics.TORQUE.rate_hz == 1000.0
    assert topics.TORQUE.priority is topics.Priority.REAL_TIME and topics.TORQUE.express
    for q in topics.QUERIES.values():
        assert q.request_type in MESSAGE_TYPES.values()
        assert q.reply_type in MESSAGE_TYPES.values()
    assert topics.PLAN_REQUEST.reply_type is Plan
    assert topics.RESET.request_type is EpisodeResetRequest


def test_status_key_is_a_template() -> None:
    """status/{service} resolves per service and subscribes by wildcard."""
    assert topics.STATUS.is_template and topics.STATUS.pattern == "status/*"
    vision = topics.STATUS.resolve(service="vision")
    assert vision.key == "status/vision" and not vision.is_template
    for bad in ("", "a/b", "*"):
        with pytest.raises(ValueError):
            topics.STATUS.resolve(service=bad)
    with pytest.raises(ValueError, match="missing"):
        topics.STATUS.resolve(other="x")


# ---------------------------------------------------------------- JSON Schema export


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("schemas")
    subprocess.run([sys.executable, "-m", "schemas", "--export", str(out)], cwd=ROOT,
                   check=True, capture_output=True, timeout=60)
    return out


def test_export_writes_one_schema_per_message(exported: Path) -> None:
    """python -m schemas --export DIR writes <Name>.schema.json for each message + envelope."""
    names = {p.name.removesuffix(".schema.json") for p in exported.glob("*.schema.json")}
    assert names == set(MESSAGE_TYPES) | {"Envelope"}
    image = json.loads((exported / "CameraImage.schema.json").read_text())
    assert "DGRP" in image["description"] and "width*height*channels" in image["description"]


@pytest.mark.parametrize("cls", list(MESSAGE_TYPES.values()), ids=lambda c: c.__name__)
def test_exported_schema_validates_examples(exported: Path, cls: type) -> None:
    """Each exported schema accepts the example message and rejects a mangled one."""
    schema = json.loads((exported / f"{cls.__name__}.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    msg = examples()[cls]
    doc = (msg.header if cls is CameraImage else msg).model_dump(mode="json")
    jsonschema.validate(doc, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**doc, "not_a_field": 1}, schema)


def test_exported_schema_checks_vector_length(exported: Path) -> None:
    """Length constraints survive the export."""
    schema = json.loads((exported / "JointState.schema.json").read_text())
    doc = examples()[JointState].model_dump(mode="json")
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**doc, "q": [0.0] * 6}, schema)


# ---------------------------------------------------------------- performance


@pytest.mark.timeout(60)
def test_joint_state_encode_decode_is_fast() -> None:
    """Regression guard: a JointState round trip is a small part of the 1 kHz tick.

    The budget is 200 us, a fifth of the 1 ms tick (typical here: 40-110 us). The
    figure is the best of five batch medians, so that a load spike on a shared
    2-core machine does not fail the test, while a slow path (a 4x regression, e.g.
    full pydantic validation on encode or a copy per field) still does.
    """
    js = examples()[JointState]
    batch_medians = []
    for batch in range(5):
        times = []
        for i in range(600):
            seq = 600 * batch + i
            t0 = time.perf_counter()
            decode(encode(js, stamp=1e-3 * seq, seq=seq, source="sim"), JointState)
            times.append(time.perf_counter() - t0)
        batch_medians.append(float(np.median(times)))
    assert min(batch_medians) < 200e-6, batch_medians
