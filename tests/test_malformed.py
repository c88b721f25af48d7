"""Malformed input on every key each service takes, while the service runs as a real OS
process (``python -m services.<name>``): random bytes, truncated frames, frames of
another type, a known type with JSON of the wrong shape, an unknown type and a wrong
schema version. Each service must stay alive, keep heartbeating, count the decode
errors per reason (where its heartbeat reports them) and never accept the
wrong-version message. The five services start once, together, each in its own
namespace (no cross-talk), all connected to this test's Zenoh session."""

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
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.bus import Bus, BusConfig
from schemas import topics
from schemas.envelope import SCHEMA_VERSION
from schemas.examples import examples
from schemas.image import CameraImage
from schemas.perception import CameraPoseMeasurement, ObjectPoseEstimate
from schemas.planning import Plan, PlanRequest, RevisionAck, TrajectoryUpdate
from schemas.robot import Clock, FingerVelocityCommand, JointState, JointTorqueCommand
from schemas.system import EpisodeResetRequest, Status
from schemas.wire import FRAME_VERSION, MAGIC, PREFIX, decode, encode

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("sim", "vision", "estimator", "planner", "controller")
EXTRA_ARGS = {"sim": ("--camera-rate", "0"), "vision": ("--status-period", "0.2")}
START_TIMEOUT = 150.0  # [s wall] first heartbeat (the planner builds its solvers first)
EXAMPLES = examples()
#: decode reasons every subscribed key must have seen after ``_hit``
REASONS = ("magic", "truncated", "wrong_type", "invalid", "schema_version", "unknown_type",
           "frame_version")


def _frame(msg: object) -> bytes:
    return encode(msg, stamp=0.5, seq=0, source="stray")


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
        out = []
        for reply in self.bus.session.get(self.key(service, suffix), payload=payload,
                                          timeout=10.0):
            out.append("ok" if reply.ok is not None else reply.err.payload.to_string())
        return out

    def wait_status(self, service: str, predicate=lambda st: True,
                    timeout: float = 20.0) -> Status:
        """The newest heartbeat once one satisfies ``predicate``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.assert_alive(service)
            with self._lock:
                beats = list(self.statuses[service])
            if beats and predicate(beats[-1]):
                return beats[-1]
            time.sleep(0.1)
        raise AssertionError(f"{service}: no matching heartbeat within {timeout} s; last: "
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

    def hit(self, service: str, suffix: str, msg_type: type) -> None:
        """Every malformed payload for ``msg_type`` on one key of ``service``."""
        for k, payload in enumerate(malformed_payloads(msg_type, seed=zlib.crc32(suffix.encode()))):
            self.put(service, suffix, payload)
            if k % 4 == 3:
                time.sleep(0.01)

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
    st = stack.wait_status("estimator", lambda s: s.counters["joint_state_received"] == 1)
    assert st.counters["joint_states"] == 1
    stack.beats_after("estimator", time.monotonic())
    stack.assert_alive("estimator")


@pytest.mark.timeout(200)
def test_planner_survives(stack: Stack) -> None:
    """Object-pose, clock and revision-ack keys and the plan queryable: alive and
    heartbeating; every bad plan request is answered with an error naming its reason,
    none is planned. (The planner's heartbeat carries no decode counters: see the report.)"""
    stack.hit("planner", topics.OBJECT_POSE.key, ObjectPoseEstimate)
    stack.hit("planner", topics.CLOCK.key, Clock)
    stack.hit("planner", topics.REVISION_ACK.key, RevisionAck)
    valid = _frame(EXAMPLES[PlanRequest])
    for payload, reason in ((_with_version(valid, SCHEMA_VERSION + 1), "schema_version"),
                            (valid[:20], "truncated"), (b"\x00" * 32, "magic"),
                            (_frame(EXAMPLES[Status]), "wrong_type")):
        errors = stack.query("planner", topics.PLAN_REQUEST.key, payload)
        assert len(errors) == 1 and reason in errors[0], (reason, errors)
    move = getattr(topics, "MOVE_REQUEST", None)
    if move is not None:
        valid = _frame(EXAMPLES[move.request_type])
        for payload, reason in ((_with_version(valid, SCHEMA_VERSION + 1), "schema_version"),
                                (b"\x00" * 32, "magic")):
            errors = stack.query("planner", move.key, payload)
            assert len(errors) == 1 and reason in errors[0], (reason, errors)
    st = stack.wait_status("planner")
    assert st.counters["requests"] == 0
    assert st.counters.get("updates_published", 0) == 0
    stack.beats_after("planner", time.monotonic())
    stack.assert_alive("planner")


@pytest.mark.timeout(200)
def test_controller_survives(stack: Stack) -> None:
    """Joint-state, plan and update keys: alive and heartbeating; no bad joint state
    produced a torque (a wrong-version one would have); a valid one afterwards does.
    (The controller's heartbeat carries no decode counters: see the report.)"""
    stack.hit("controller", topics.JOINT_STATE.key, JointState)
    stack.hit("controller", topics.PLAN.key, Plan)
    stack.hit("controller", topics.UPDATE.key, TrajectoryUpdate)
    time.sleep(1.0)
    st = stack.wait_status("controller")
    assert st.counters["ticks"] == 0 and not stack.torques
    assert st.counters.get("plans_rejected", 0) == 0 and st.counters.get(
        "updates_rejected", 0) == 0
    stack.put("controller", topics.JOINT_STATE.key, _frame(EXAMPLES[JointState]))
    st = stack.wait_status("controller", lambda s: s.counters["ticks"] == 1)
    deadline = time.monotonic() + 5.0
    while not stack.torques and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(stack.torques) == 1
    stack.beats_after("controller", time.monotonic())
    stack.assert_alive("controller")
