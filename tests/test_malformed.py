"""Malformed input on every key each service takes, while the service runs as a real OS
process (``python -m services.<name>``): random bytes, truncated frames, frames of
another type, a known type with JSON of the wrong shape, an unknown type and a wrong
schema version. Each service must stay alive, keep heartbeating, count in its
heartbeat exactly the decode errors per reason that this test's own decoder gives for
the payloads sent, never accept the wrong-version message, and still do its job with
valid input afterwards. The payloads of a key come from a fixed seed (crc32 of the
key, :func:`payload_seed`), named in every failure message. The five services start
once, together, each in its own namespace (no cross-talk), all connected to this
test's Zenoh session."""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
import zlib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.bus import Bus, BusConfig
from schemas import topics
from schemas.envelope import SCHEMA_VERSION
from schemas.errors import DecodeError
from schemas.examples import examples
from schemas.image import CameraImage
from schemas.perception import CameraPoseMeasurement, ObjectPoseEstimate
from schemas.planning import MoveRequest, Plan, PlanRequest, RevisionAck
from schemas.robot import Clock, FingerVelocityCommand, JointState, JointTorqueCommand
from schemas.system import EpisodeResetRequest, Status
from schemas.wire import FRAME_VERSION, MAGIC, PREFIX, decode, encode
from tests.controller_plans import joint_move_plan, update_from
from tests.waiting import LOADED_S

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("sim", "vision", "estimator", "planner", "controller")
EXTRA_ARGS = {"sim": ("--camera-rate", "0"), "vision": ("--status-period", "0.2")}
START_TIMEOUT = 150.0  # [s wall] first heartbeat (the planner builds its solvers first)
EXAMPLES = examples()
#: decode reasons every subscribed key must have seen after ``_hit``
REASONS = ("magic", "truncated", "wrong_type", "invalid", "schema_version", "unknown_type",
           "frame_version")


def _frame(msg: object, stamp: float = 0.5, seq: int = 0) -> bytes:
    return encode(msg, stamp=stamp, seq=seq, source="stray")


def _with_version(data: bytes, version: int) -> bytes:
    """The frame with another schema version in its prefix."""
    return data[:6] + struct.pack("<H", version) + data[8:]


def _raw(type_name: str, header: bytes, version: int = SCHEMA_VERSION,
         frame_version: int = FRAME_VERSION) -> bytes:
    name = type_name.encode()
    return PREFIX.pack(MAGIC, frame_version, len(name), version, len(header)) + name + header


def malformed_payloads(msg_type: type, seed: int = 0) -> list[bytes]:
    """Bad payloads for a key that carries ``msg_type``; one per listed reason at least."""
    rng = np.random.default_rng(seed)
    valid = _frame(EXAMPLES[msg_type])
    other = Status if msg_type is not Status else JointState
    name = msg_type.__name__
    body = {"stamp": 0.5, "seq": 0, "source": "stray", "valid": True}
    return [
        b"",  # truncated
        rng.bytes(7),  # truncated
        rng.bytes(64),  # magic
        rng.bytes(4096),  # magic
        MAGIC + rng.bytes(60),  # frame_version (or another prefix failure)
        valid[: len(valid) // 2],  # truncated
        valid[:PREFIX.size + 3],  # truncated
        _frame(EXAMPLES[other]),  # wrong_type
        _raw(name, json.dumps([1, 2, 3]).encode()),  # invalid: JSON, not an object
        _raw(name, json.dumps({**body, "msg": {"nonsense": "x"}}).encode()),  # invalid
        _raw(name, json.dumps({**body, "msg": 42}).encode()),  # invalid
        _raw(name, b"{not json"),  # invalid
        _raw("NoSuchMessage", json.dumps({**body, "msg": {}}).encode()),  # unknown_type
        _raw(name, json.dumps({**body, "msg": {}}).encode(), frame_version=9),  # frame_version
        _with_version(valid, SCHEMA_VERSION + 1),  # schema_version: valid otherwise
        _with_version(valid, 0),  # schema_version
    ]


def payload_seed(suffix: str) -> int:
    """The fixed seed of the malformed payloads for key ``suffix`` (crc32, not
    ``hash()``, which changes from run to run)."""
    return zlib.crc32(suffix.encode())


def expected_reasons(msg_type: type, seed: int) -> dict[str, int]:
    """How many of ``malformed_payloads(msg_type, seed)`` fail with each decode reason,
    by this test's own decoder (the services run the same one)."""
    out: Counter[str] = Counter()
    for k, payload in enumerate(malformed_payloads(msg_type, seed)):
        try:
            decode(payload, msg_type)
        except DecodeError as exc:
            out[exc.reason] += 1
        else:
            raise AssertionError(f"payload {k} of seed {seed} decodes as {msg_type.__name__}")
    return dict(out)


# ---------------------------------------------------------------------- the processes
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """The five services, their namespaces, and this test's view of their heartbeats."""

    def __init__(self, tmp: Path) -> None:
        self.base = f"malformed-{uuid.uuid4().hex[:8]}"
        self.ns = {s: f"{self.base}-{s}" for s in SERVICES}
        self.port = _free_port()
        self.bus = Bus(BusConfig.loopback(self.base, "stray", listen_port=self.port))
        self.logs = {s: tmp / f"{s}.log" for s in SERVICES}
        self.statuses: dict[str, list[Status]] = {s: [] for s in SERVICES}
        self.torques: list = []
        self.seeds: dict[str, dict[str, int]] = {s: {} for s in SERVICES}  # key -> seed
        self._lock = threading.Lock()
        self._subs = [
            self.bus.session.declare_subscriber("dyngrasp/*/status/*", self._on_status),
            self.bus.session.declare_subscriber(
                f"dyngrasp/{self.ns['controller']}/{topics.TORQUE.key}",
                lambda s: self.torques.append(s)),
        ]
        self.procs: dict[str, subprocess.Popen] = {}
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        for s in SERVICES:
            cmd = [sys.executable, "-m", f"services.{s}", "--run-id", self.ns[s],
                   "--connect", f"tcp/127.0.0.1:{self.port}", *EXTRA_ARGS.get(s, ())]
            with open(self.logs[s], "wb") as out:
                self.procs[s] = subprocess.Popen(cmd, cwd=ROOT, stdout=out,
                                                 stderr=subprocess.STDOUT, env=env,
                                                 start_new_session=True)

    def _on_status(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        for s, ns in self.ns.items():
            if key.startswith(f"dyngrasp/{ns}/"):
                try:
                    _, st = decode(sample.payload.to_bytes(), Status)
                except Exception:
                    return
                with self._lock:
                    self.statuses[s].append(st)

    def key(self, service: str, suffix: str) -> str:
        return f"dyngrasp/{self.ns[service]}/{suffix}"

    def put(self, service: str, suffix: str, payload: bytes) -> None:
        self.bus.session.put(self.key(service, suffix), payload,
                             congestion_control=zenoh.CongestionControl.BLOCK)

    def query(self, service: str, suffix: str, payload: bytes) -> list[str]:
        """Error texts of the replies (an ok reply gives ``"ok"``)."""
        return [r if isinstance(r, str) else "ok" for r in self.replies(service, suffix, payload)]

    def replies(self, service: str, suffix: str, payload: bytes,
                timeout: float = 10.0) -> list[str | bytes]:
        """The replies to one query: the payload of an ok reply, the text of an error."""
        out: list[str | bytes] = []
        for reply in self.bus.session.get(self.key(service, suffix), payload=payload,
                                          timeout=timeout):
            out.append(reply.ok.payload.to_bytes() if reply.ok is not None
                       else reply.err.payload.to_string())
        return out

    def wait_status(self, service: str, predicate=lambda st: True,
                    timeout: float = LOADED_S) -> Status:
        """The newest heartbeat once one satisfies ``predicate``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.assert_alive(service)
            with self._lock:
                beats = list(self.statuses[service])
            if beats and predicate(beats[-1]):
                return beats[-1]
            time.sleep(0.1)
        raise AssertionError(f"{service}: no matching heartbeat within {timeout} s; "
                             f"payload seeds {self.seeds[service]}; last: "
                             f"{beats[-1] if beats else None}\n{self.log_tail(service)}")

    def beats_after(self, service: str, t_wall: float, n: int = 2,
                    timeout: float = 10.0) -> None:
        """At least ``n`` more heartbeats arrive after now."""
        with self._lock:
            start = len(self.statuses[service])
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.statuses[service]) >= start + n:
                    return
            time.sleep(0.05)
        raise AssertionError(f"{service} stopped heartbeating\n{self.log_tail(service)}")

    def assert_alive(self, service: str) -> None:
        rc = self.procs[service].poll()
        assert rc is None, f"{service} exited with {rc}\n{self.log_tail(service)}"

    def log_tail(self, service: str) -> str:
        return self.logs[service].read_text(errors="replace")[-3000:]

    def hit(self, service: str, suffix: str, msg_type: type) -> dict[str, int]:
        """Every malformed payload for ``msg_type`` on one key of ``service``; returns
        the decode errors by reason they must cause (:func:`expected_reasons`)."""
        seed = payload_seed(suffix)
        self.seeds[service][suffix] = seed
        for k, payload in enumerate(malformed_payloads(msg_type, seed)):
            self.put(service, suffix, payload)
            if k % 4 == 3:
                time.sleep(0.01)
        return expected_reasons(msg_type, seed)

    def wait_counted(self, service: str, expected: dict[str, dict[str, int]],
                     timeout: float = LOADED_S, at_least: dict[str, int] | None = None) -> Status:
        """Poll the heartbeat of ``service`` until ``<prefix>_decode_errors`` reaches
        the expected total of each prefix (and each counter of ``at_least`` its value:
        a heartbeat built before the last bad query was answered may arrive after it),
        then check the totals and the counts per reason exactly (``expected``: prefix ->
        reason -> count); the heartbeat."""
        def reached(st: Status) -> bool:
            return (all(st.counters.get(f"{prefix}_decode_errors", 0) >= sum(by.values())
                        for prefix, by in expected.items())
                    and all(st.counters.get(k, 0) >= n for k, n in (at_least or {}).items()))

        st = self.wait_status(service, reached, timeout)
        for prefix, by in expected.items():
            where = f"{service} {prefix}: payload seeds {self.seeds[service]}"
            assert st.counters[f"{prefix}_decode_errors"] == sum(by.values()), where
            assert _reasons(st.counters, f"{prefix}_decode_errors") == by, where
        return st

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 15.0
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)
        for sub in self._subs:
            sub.undeclare()
        self.bus.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    st = Stack(tmp_path_factory.mktemp("malformed"))
    try:
        for s in SERVICES:
            st.wait_status(s, timeout=START_TIMEOUT)
        time.sleep(0.3)  # the services' declarations have reached this session
        yield st
    finally:
        st.close()


def _reasons(counters: dict[str, int], prefix: str) -> dict[str, int]:
    head = f"{prefix}_"
    return {k[len(head):]: v for k, v in counters.items() if k.startswith(head)}


def _counted(prefix: str, n: int):
    """Predicate: every reason of REASONS counted on ``<prefix>_<reason>``, total >= n."""
    def ok(st: Status) -> bool:
        by = _reasons(st.counters, prefix)
        return all(by.get(r, 0) >= 1 for r in REASONS) and sum(by.values()) >= n
    return ok


N_BAD = len(malformed_payloads(JointState))


# ---------------------------------------------------------------------- the services
@pytest.mark.timeout(200)
def test_sim_survives_and_counts(stack: Stack) -> None:
    """Torque and finger keys: decode errors per reason, nothing received; the reset
    queryable answers each bad request with an error naming the reason."""
    stack.hit("sim", topics.TORQUE.key, JointTorqueCommand)
    stack.hit("sim", topics.FINGER_VELOCITY.key, FingerVelocityCommand)
    valid = _frame(EpisodeResetRequest(start_state="a", seed=1))
    errors = stack.query("sim", topics.RESET.key, _with_version(valid, SCHEMA_VERSION + 1))
    assert len(errors) == 1 and "schema_version" in errors[0], errors
    assert "wrong_type" in stack.query("sim", topics.RESET.key, _frame(EXAMPLES[Status]))[0]
    assert "magic" in stack.query("sim", topics.RESET.key, b"garbage-bytes")[0]
    st = stack.wait_status("sim", lambda s: (
        _counted("torque_decode_errors", N_BAD)(s)
        and _counted("finger_velocity_decode_errors", N_BAD)(s)
        and s.counters.get("reset_request_errors", 0) >= 3))
    assert st.counters["torque_received"] == 0 and st.counters["finger_velocity_received"] == 0
    assert st.counters["torque_decode_errors"] == N_BAD
    assert st.counters["torque_decode_errors_schema_version"] == 2
    assert st.counters["resets"] == 1  # the one at start-up: no bad request reset the sim
    assert st.counters["torque_accepted"] == 0
    stack.beats_after("sim", time.monotonic())
    stack.assert_alive("sim")


@pytest.mark.timeout(200)
def test_vision_survives_and_counts(stack: Stack) -> None:
    """Image key: decode errors per reason; a wrong-version image is never processed;
    a valid (tiny) image afterwards still gets its answer."""
    stack.hit("vision", topics.IMAGE.key, CameraImage)
    st = stack.wait_status("vision", _counted("decode_errors", N_BAD))
    assert st.counters["images"] == 0 and st.counters["received"] == 0
    assert st.counters["decode_errors_schema_version"] == 2
    stack.put("vision", topics.IMAGE.key, _frame(EXAMPLES[CameraImage]))
    st = stack.wait_status("vision", lambda s: s.counters["images"] == 1)
    assert st.counters["bad_images"] == 1 and st.counters["received"] == 1
    stack.beats_after("vision", time.monotonic())
    stack.assert_alive("vision")


@pytest.mark.timeout(200)
def test_estimator_survives_and_counts(stack: Stack) -> None:
    """Joint-state and camera-pose keys: decode errors per reason, nothing accepted; a
    valid joint state afterwards is taken."""
    stack.hit("estimator", topics.JOINT_STATE.key, JointState)
    stack.hit("estimator", topics.CAMERA_POSE.key, CameraPoseMeasurement)
    st = stack.wait_status("estimator", lambda s: (
        _counted("joint_state_decode_errors", N_BAD)(s)
        and _counted("camera_pose_decode_errors", N_BAD)(s)))
    assert st.counters["joint_state_received"] == 0 and st.counters["camera_pose_received"] == 0
    assert st.counters["joint_states"] == 0 and st.counters["measurements_accepted"] == 0
    assert st.counters["joint_state_decode_errors_schema_version"] == 2
    stack.put("estimator", topics.JOINT_STATE.key, _frame(EXAMPLES[JointState]))
    # the filter's count, not the subscription's: that one is counted before the callback
    st = stack.wait_status("estimator", lambda s: s.counters["joint_states"] == 1)
    assert st.counters["joint_state_received"] == 1
    stack.beats_after("estimator", time.monotonic())
    stack.assert_alive("estimator")


def _until(predicate, what: str, timeout: float = 10.0) -> None:
    """Poll ``predicate()`` until it holds; fail after ``timeout`` [s wall]."""
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"not within {timeout} s: {what}"
        time.sleep(0.02)


@pytest.mark.timeout(200)
def test_planner_counts_and_still_plans(stack: Stack) -> None:
    """Object-pose, clock and revision-ack keys: the heartbeat counts exactly the
    decode errors per reason, nothing received; every bad plan or move request is
    answered with an error naming its reason and counted, none is planned. Afterwards
    each key takes a valid message and a valid move request is planned, answered and
    published, starting after the sim time of the valid clock."""
    expected = {name: stack.hit("planner", topic.key, topic.msg_type)
                for name, topic in (("object_pose", topics.OBJECT_POSE), ("clock", topics.CLOCK),
                                    ("revision_ack", topics.REVISION_ACK))}
    valid = _frame(EXAMPLES[PlanRequest])
    for payload, reason in ((_with_version(valid, SCHEMA_VERSION + 1), "schema_version"),
                            (valid[:20], "truncated"), (b"\x00" * 32, "magic"),
                            (_frame(EXAMPLES[Status]), "wrong_type")):
        errors = stack.query("planner", topics.PLAN_REQUEST.key, payload)
        assert len(errors) == 1 and reason in errors[0], (reason, errors)
    valid = _frame(EXAMPLES[MoveRequest])
    for payload, reason in ((_with_version(valid, SCHEMA_VERSION + 1), "schema_version"),
                            (b"\x00" * 32, "magic")):
        errors = stack.query("planner", topics.MOVE_REQUEST.key, payload)
        assert len(errors) == 1 and reason in errors[0], (reason, errors)
    st = stack.wait_counted("planner", expected,
                            at_least={"plan_request_errors": 4, "move_request_errors": 2})
    assert st.counters["plan_request_errors"] == 4 and st.counters["move_request_errors"] == 2
    for name in expected:
        assert st.counters[f"{name}_received"] == 0, name
    assert st.counters["requests"] == 0 and st.counters["moves"] == 0
    assert st.counters["updates_published"] == 0 and st.counters["revision_feedback"] == 0

    plans: list[Plan] = []
    sub = stack.bus.session.declare_subscriber(
        stack.key("planner", topics.PLAN.key),
        lambda sample: plans.append(decode(sample.payload.to_bytes(), Plan)[1]))
    try:
        stack.put("planner", topics.CLOCK.key, _frame(Clock(t=2.0, step=2000, mode="lockstep")))
        stack.put("planner", topics.OBJECT_POSE.key, _frame(EXAMPLES[ObjectPoseEstimate]))
        stack.put("planner", topics.REVISION_ACK.key,
                  _frame(RevisionAck(result="report", accepted=None)))
        st = stack.wait_status("planner", lambda s: all(
            s.counters[f"{name}_received"] == 1 for name in expected))
        assert st.counters["revision_feedback"] == 1
        request = EXAMPLES[MoveRequest].model_copy(update={"t_start": 1.0})
        replies = stack.replies("planner", topics.MOVE_REQUEST.key, _frame(request),
                                timeout=30.0)
        assert len(replies) == 1 and isinstance(replies[0], bytes), replies
        _, plan = decode(replies[0], Plan)
        assert plan.ok and plan.request_id == request.request_id, plan.failure
        assert plan.segments[0].t_start == pytest.approx(2.5)  # clock 2.0 + START_MARGIN_S
        _until(lambda: plans, "the move plan published on planner/plan")
        assert plans[0] == plan
    finally:
        sub.undeclare()
    st = stack.wait_status("planner", lambda s: s.counters["moves"] == 1)
    assert st.counters["plan_request_errors"] == 4 and st.counters["move_request_errors"] == 2
    for name, by in expected.items():
        assert st.counters[f"{name}_decode_errors"] == sum(by.values()), name
    stack.beats_after("planner", time.monotonic())
    stack.assert_alive("planner")


@pytest.mark.timeout(200)
def test_controller_counts_and_still_tracks(stack: Stack) -> None:
    """Joint-state, plan and update keys: the heartbeat counts exactly the decode
    errors per reason, nothing received; no bad joint state produced a torque (a
    wrong-version one would have). Afterwards a valid joint state is answered with a
    torque, a valid plan and update are accepted, and the plan is tracked."""
    expected = {name: stack.hit("controller", topic.key, topic.msg_type)
                for name, topic in (("joint_state", topics.JOINT_STATE),
                                    ("plan", topics.PLAN), ("update", topics.UPDATE))}
    st = stack.wait_counted("controller", expected)
    for name in expected:
        assert st.counters[f"{name}_received"] == 0, name
    assert st.counters["ticks"] == 0 and not stack.torques
    assert st.counters["plans_rejected"] == 0 and st.counters["updates_rejected"] == 0
    assert st.counters["revision_seen"] == -1

    state = EXAMPLES[JointState]
    stack.put("controller", topics.JOINT_STATE.key, _frame(state, stamp=0.5, seq=0))
    st = stack.wait_status("controller", lambda s: s.counters["ticks"] == 1)
    assert st.counters["hold_ticks"] == 1 and st.counters["joint_state_received"] == 1
    _until(lambda: stack.torques, "a torque for the valid joint state")
    q0 = np.asarray(state.q)
    plan = joint_move_plan(q0, q0 + 0.05, t_start=1.0, duration=1.0, revision=1)
    stack.put("controller", topics.PLAN.key, _frame(plan, stamp=0.5))
    st = stack.wait_status("controller", lambda s: s.counters["revision_accepted"] == 1)
    assert st.counters["plan_received"] == 1 and st.counters["plans_rejected"] == 0
    stack.put("controller", topics.JOINT_STATE.key, _frame(state, stamp=1.5, seq=1))
    st = stack.wait_status("controller", lambda s: s.counters["ticks"] == 2)
    assert st.counters["hold_ticks"] == 1  # the second tick tracked the plan
    _until(lambda: len(stack.torques) == 2, "a torque for the second joint state")
    update = update_from(plan.segments[0], q0 + 0.06, valid_from=1.6, base_revision=1,
                         revision=2)
    stack.put("controller", topics.UPDATE.key, _frame(update, stamp=1.5))
    st = stack.wait_status("controller", lambda s: s.counters["revision_accepted"] == 2)
    assert st.counters["update_received"] == 1 and st.counters["updates_rejected"] == 0
    _, last = decode(stack.torques[-1].payload.to_bytes(), JointTorqueCommand)
    assert last.step == 1500
    for name, by in expected.items():
        assert st.counters[f"{name}_decode_errors"] == sum(by.values()), name
    stack.beats_after("controller", time.monotonic())
    stack.assert_alive("controller")
