"""Replay of one service against a run's recorded messages (issue 19).

A run folder holds the services' command lines (``services.json``) and every message
of the run (``messages.dgrec``, :mod:`launcher.message_log`). :func:`replay` builds the
service with the command line it ran with (its own ``parser()`` and ``build(ctx)``) on
an in-memory bus, runs it, feeds it the recorded frames of its input topics in the
recorded order, asks it the recorded queries (the launcher's reset, plan, move and view
requests) when their turn comes, and compares what it publishes and answers with the
recorded outputs of the last episode (by the messages' ``episode`` field, else after
the last step back of the stamps; before the first reset request nothing is
synchronised, :func:`common.sync.after_first_reset`).

In the deterministic lockstep a stage's outputs depend on the sim-time stamps of its
inputs only, so a replay reproduces them exactly (:data:`EXACT`) on the machine that
recorded them, and to the last digits elsewhere (:data:`OTHER_MACHINE`). Left out of
the comparison: the controller's periodic revision reports (sent at wall-clock times),
the wall-clock durations of the planner's solves (:data:`WALL_CLOCK_FIELDS`), a state
the sim sent again while it waited, and outputs stamped after the recording's last
input (the answers to the inputs a run ended with, which the stopped service never
sent; counted in ``after_end``). The vision service needs a run recorded with its
images (``launch.py --record-images``).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import struct
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.bus import MemoryNetwork
from common.errors import QueryError
from common.faults import for_service
from common.node import ServiceContext
from common.recording import Recorder
from launcher.errors import LaunchError
from launcher.message_log import RecordedMessage, frame_head, read_messages
from schemas import topics
from schemas.image import CameraImage

__all__ = ["EXACT", "OTHER_MACHINE", "REPLAYABLE", "ReplayError", "ReplayResult", "ReplaySpec",
           "Tolerance", "compare", "replay"]


class ReplayError(Exception):
    """A run folder or a service that cannot be replayed."""


@dataclass(frozen=True)
class ReplaySpec:
    """What a service takes and gives, as topic keys. ``paced``: inputs that the service
    keeps only the newest of, fed one at a time: an input stamped s after the service
    published ``paced[key]`` stamped s (the sim's torque of step k after its state k)."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    paced: tuple[tuple[str, str], ...] = ()


_REPLY = topics.QUERY_REPLY_SUFFIX
_PLANNER_QUERIES = ("planner/plan_request", "planner/move_request", "planner/view_request")

#: the services that replay from the recorded messages alone; an input that is a query
#: (:data:`schemas.topics.QUERIES`) is asked, and its reply compared with the recorded one
REPLAYABLE: dict[str, ReplaySpec] = {
    "sim": ReplaySpec(
        inputs=("sim/reset", "controller/torque", "controller/finger_velocity",
                "launch/halt"),
        outputs=("sim/joint_state", "sim/clock", "sim/image", "sim/truth", "sim/unsafe",
                 "sim/reset" + _REPLY),
        paced=(("controller/torque", "sim/joint_state"),)),
    "vision": ReplaySpec(inputs=("sim/image",), outputs=("vision/camera_pose",)),
    "estimator": ReplaySpec(inputs=("sim/joint_state", "vision/camera_pose"),
                            outputs=("estimator/object_pose",)),
    "planner": ReplaySpec(
        inputs=("sim/clock", "estimator/object_pose", "controller/revision_ack",
                "launch/progress", *_PLANNER_QUERIES),
        outputs=("planner/progress", "planner/plan", "planner/update",
                 *(k + _REPLY for k in _PLANNER_QUERIES))),
    "controller": ReplaySpec(inputs=("sim/joint_state", "planner/plan", "planner/update",
                                     "planner/progress"),
                             outputs=("controller/torque", "controller/revision_ack")),
}

_PIXELS = "pixels_sha256"

#: fields that hold wall-clock durations: left out of the comparison
WALL_CLOCK_FIELDS = frozenset({"build_time_s", "solve_time_s", "compute_wall_ms"})


@dataclass
class ReplayResult:
    """The comparison of one replay: per output key the messages compared, and the
    differences (the first ones)."""

    service: str
    compared: dict[str, int] = field(default_factory=dict)
    differences: list[str] = field(default_factory=list)
    #: per key, replayed outputs stamped after the recording's last input: the answers
    #: to the inputs the run ended with, which the stopped service never sent
    after_end: dict[str, int] = field(default_factory=dict)
    #: outputs the run did not record, so not compared (the sim's images of a run
    #: without ``--record-images``)
    not_recorded: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Every output reproduced."""
        return not self.differences


def _episode_start(messages: list[RecordedMessage]) -> int:
    """Index of the first message of the last episode of one key's stream (after the
    last step back of the stamps), 0 when the stream never restarts."""
    start = 0
    for i in range(1, len(messages)):
        if messages[i].envelope.stamp < messages[i - 1].envelope.stamp - 1e-9:
            start = i
    return start


def _comparable(key: str, messages: list[RecordedMessage]) -> list[tuple[float, bool, Any]]:
    """(stamp, valid, message fields) of the last episode's messages of ``key`` (by their
    ``episode`` field where they have one, else after the last step back of the stamps);
    a state the sim sent again (the same stamp, while it waited) is left out."""
    rows = [(m, _body(m)) for m in messages if m.envelope is not None]
    rows = [(m, b) for m, b in rows if b is not None]
    episodes = [b.get("episode") for _, b in rows]
    if rows and all(isinstance(e, int) for e in episodes):
        rows = [r for r, e in zip(rows, episodes, strict=True) if e == max(episodes)]
    else:
        rows = rows[_episode_start([m for m, _ in rows]):]
    out: list[tuple[float, bool, Any]] = []
    for m, body in rows:
        if key == "controller/revision_ack" and body.get("result") == "report":
            continue  # sent with every heartbeat: wall-clock times
        if (key == topics.JOINT_STATE.key and out and out[-1][0] == m.envelope.stamp
                and out[-1][2] == body):
            continue  # sent again, the same state
        out.append((m.envelope.stamp, m.envelope.valid, body))
    return out


def _body(m: RecordedMessage) -> dict[str, Any] | None:
    """The compared fields of one message: an image's header and a digest of its pixels
    (the header alone when its pixels were not recorded)."""
    if isinstance(m.message, CameraImage):
        body = m.message.header.model_dump()
        body[_PIXELS] = hashlib.sha256(m.message.pixels.tobytes()).hexdigest()
        return body
    if m.message is None:
        head = frame_head(m.frame)
        return head[1].get("msg") if head is not None else None
    return _without_wall_clock(m.message.model_dump())


def _pixels_where_both(a: list[tuple[float, bool, Any]],
                       b: list[tuple[float, bool, Any]], pixels: bool = True) -> None:
    """Compare the pixels of an image only where both sides have them (and ``pixels``)."""
    for x, y in zip(a, b, strict=False):
        if not pixels or (_PIXELS in x[2]) != (_PIXELS in y[2]):
            x[2].pop(_PIXELS, None)
            y[2].pop(_PIXELS, None)


def _without_wall_clock(body: Any) -> Any:
    """``body`` without the fields of :data:`WALL_CLOCK_FIELDS`, at any depth."""
    if isinstance(body, dict):
        return {k: _without_wall_clock(v) for k, v in body.items()
                if k not in WALL_CLOCK_FIELDS}
    if isinstance(body, list):
        return [_without_wall_clock(v) for v in body]
    return body


@dataclass(frozen=True)
class Tolerance:
    """How closely a replay must agree: floats within ``atol`` + ``rtol`` |recorded|
    (0, 0: bit for bit), the images' pixels compared or only their headers."""

    atol: float = 0.0
    rtol: float = 0.0
    pixels: bool = True


EXACT = Tolerance()
#: a machine other than the recording's (another CPU, another BLAS kernel): the last
#: digits differ (measured: 1e-14 relative with another OpenBLAS core, below 1e-13
#: absolute in the estimator on another CPU), and so may the renderer's pixels
OTHER_MACHINE = Tolerance(atol=1e-12, rtol=1e-9, pixels=False)


def _diff(a: Any, b: Any, path: str, tol: Tolerance = EXACT) -> str | None:
    """The first place where ``b`` differs from ``a``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in a.keys() | b.keys():
            if k not in a or k not in b:
                return f"{path}.{k}: only in {'replay' if k in b else 'the recording'}"
            d = _diff(a[k], b[k], f"{path}.{k}", tol)
            if d:
                return d
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return f"{path}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = _diff(x, y, f"{path}[{i}]", tol)
            if d:
                return d
        return None
    if isinstance(a, float) and isinstance(b, float) and (tol.atol > 0 or tol.rtol > 0):
        return None if abs(a - b) <= tol.atol + tol.rtol * abs(a) else \
            f"{path}: recorded {a!r}, replayed {b!r}"
    return None if a == b else f"{path}: recorded {a!r}, replayed {b!r}"


def compare(key: str, recorded: list[tuple[float, bool, Any]],
            replayed: list[tuple[float, bool, Any]], tol: Tolerance = EXACT,
            limit: int = 5, prefix: bool = False) -> list[str]:
    """The first ``limit`` differences between the recorded and replayed messages;
    ``prefix``: the recording is cut short, so the replay may give more (never fewer)."""
    out: list[str] = []
    for i, (a, b) in enumerate(zip(recorded, replayed, strict=False)):
        d = _diff(a, b, f"{key}[{i}] (stamp {a[0]:.3f} s)", tol)
        if d:
            out.append(d)
            if len(out) >= limit:
                return out
    if len(recorded) > len(replayed) or (len(recorded) < len(replayed) and not prefix):
        out.append(f"{key}: {len(recorded)} recorded, {len(replayed)} replayed messages")
    return out


def _service_args(run_dir: Path, service: str) -> tuple[str, list[str]]:
    path = run_dir / "services.json"
    if not path.exists():
        raise ReplayError(f"{path} not found: not a run folder of launch.py")
    for row in json.loads(path.read_text()):
        if row["name"] == service:
            return row["module"], list(row["args"])
    raise ReplayError(f"{service} is not in {path}")


def without_deployment(argv: list[str]) -> list[str]:
    """The command line without the bus and the recording: a replay runs on an
    in-memory bus and records nothing."""
    drop_with_value = {"--connect", "--listen", "--zenoh-auth", "--zenoh-mode", "--rrd-dir",
                       "--recording-id", "--viewer"}
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in drop_with_value:
            skip = True
            continue
        out.append(a)
    return out


class _Outputs:
    """What the replayed service publishes, by key, as it comes."""

    def __init__(self, keys: tuple[str, ...], primary: str) -> None:
        self.got: dict[str, list[RecordedMessage]] = {k: [] for k in keys}
        self.primary = primary  # (the others include heartbeat-timed ones)
        self.last = time.monotonic()  # [s wall] of the newest primary output
        self.episode = 0  # the sim's episode after the newest reset reply
        self.cond = threading.Condition()

    def add(self, key: str, env: Any, msg: Any) -> None:
        with self.cond:
            if key.endswith(topics.QUERY_REPLY_SUFFIX) and isinstance(
                    getattr(msg, "episode", None), int):
                self.episode = max(self.episode, msg.episode)  # a reset's reply
            seen = self.got[key]
            if key == self.primary and not (seen and seen[-1].envelope.stamp == env.stamp):
                self.last = time.monotonic()  # (a state sent again while waiting is not new)
            seen.append(RecordedMessage(key, env, msg, b"", False))
            self.cond.notify_all()

    def wait_for_stamp(self, key: str, stamp: float, timeout_s: float) -> None:
        """Until the newest output of ``key`` is stamped ``stamp`` or later, in the
        episode of the newest reset reply (a state of the episode before, stamped later,
        does not count)."""
        def reached() -> bool:
            out = self.got[key]
            if not out or out[-1].envelope.stamp < stamp - 1e-9:
                return False
            episode = getattr(out[-1].message, "episode", None)
            return episode is None or episode >= self.episode
        with self.cond:
            if not self.cond.wait_for(reached, timeout=timeout_s):
                raise ReplayError(f"the replayed service published no {key} at "
                                  f"{stamp:.3f} s within {timeout_s:g} s")

    def restart_quiet(self) -> None:
        """Count the quiet time from now (the feeding is over)."""
        with self.cond:
            self.last = time.monotonic()

    def quiet_for(self, settle_s: float) -> bool:
        with self.cond:
            return time.monotonic() - self.last > settle_s


def replay(run_dir: Path, service: str, tol: Tolerance = EXACT, settle_s: float = 3.0,
           timeout_s: float = 600.0) -> ReplayResult:
    """Replay ``service`` of the run in ``run_dir`` and compare (module docstring). A
    folder whose recording is ``messages.dgrec.gz`` holds a cut recording (the CI
    fixture, :mod:`replay.fixture`): the replay may then give more than was kept."""
    if service not in REPLAYABLE:
        raise ReplayError(f"{service} cannot be replayed; replayable: "
                          f"{', '.join(REPLAYABLE)}")
    spec = REPLAYABLE[service]
    module_name, argv = _service_args(Path(run_dir), service)
    main = importlib.import_module(f"{module_name}.__main__")
    args = main.parser().parse_args(without_deployment(argv))
    path = Path(run_dir) / "messages.dgrec"
    cut = not path.exists() and path.with_suffix(".dgrec.gz").exists()
    if not cut and not path.exists():
        raise ReplayError(f"{path} not found: the run kept no message log "
                          "(--no-message-log)")
    try:
        messages = list(read_messages(path.with_suffix(".dgrec.gz") if cut else path))
    except (LaunchError, OSError, struct.error) as exc:
        raise ReplayError(f"cannot read the recording: {exc}") from exc
    if not any(m.key in spec.inputs for m in messages):
        raise ReplayError(f"the recording holds no input of {service} "
                          f"({', '.join(spec.inputs)})")
    if not any(m.key in spec.outputs for m in messages):
        raise ReplayError(f"the recording holds no output of {service}: nothing to compare")
    messages, frames = _with_pixels(messages, spec, cut)
    net = MemoryNetwork()
    bus, feeder = net.bus(service, "replay"), net.bus("recording", "replay")
    out = _Outputs(spec.outputs, spec.outputs[0])
    for key in spec.outputs:
        if key in topics.TOPICS:
            feeder.subscribe(topics.TOPICS[key], lambda env, msg, k=key: out.add(k, env, msg))
    ctx = ServiceContext(service=service, args=args, bus=bus,
                         recorder=Recorder(service, None, ""),
                         faults=for_service(args.fault, service))
    node = main.build(ctx)
    runner = threading.Thread(target=node.run, daemon=True, name=f"replayed {service}")
    runner.start()  # as run_service does: the sim steps in it, the others wait
    try:
        _feed(feeder, messages, spec, out)
        out.restart_quiet()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not out.quiet_for(settle_s):
            time.sleep(0.1)  # until the service stops publishing
    finally:
        node.stop()
        runner.join(timeout=30.0)
        close = getattr(node, "close", None)
        if close is not None:
            close()
        for fn in ctx.cleanups:
            fn()
    result = ReplayResult(service)
    recorded = {k: [m for m in messages if m.key == k
                    and (frames is None or m.message.frame_index in frames)]
                for k in spec.outputs}
    fed = [m.envelope.stamp for m in messages if m.key in spec.inputs and m.envelope]
    for key in spec.outputs:
        if key == topics.IMAGE.key and not recorded[key]:
            result.not_recorded.append(key)  # images not recorded (no --record-images)
            continue
        a, b = _comparable(key, recorded[key]), _comparable(key, out.got[key])
        if not cut and fed and len(b) > len(a) and all(x[0] > fed[-1] for x in b[len(a):]):
            result.after_end[key] = len(b) - len(a)
            b = b[:len(a)]
        _pixels_where_both(a, b, tol.pixels)
        result.compared[key] = len(a)
        result.differences += compare(key, a, b, tol, prefix=cut)
    return result


def _with_pixels(messages: list[RecordedMessage], spec: ReplaySpec,
                 cut: bool) -> tuple[list[RecordedMessage], set[int] | None]:
    """The messages to replay a service that takes images, and the frame indices whose
    outputs are compared (None: every output; the service takes no images). A cut
    recording (the CI fixture) may keep the pixels of its first frames only: the replay
    then takes those and compares their measurements."""
    if topics.IMAGE.key not in spec.inputs:
        return messages, None
    images = [m for m in messages if m.key == topics.IMAGE.key]
    kept = [m for m in images if not m.pixels_left_out and m.message is not None]
    if not kept or (len(kept) < len(images) and not cut):
        raise ReplayError("the run's images were recorded without pixels; the vision "
                          "service needs them (launch.py --record-images)")
    kept_ids = {id(m) for m in kept}
    return ([m for m in messages if m.key != topics.IMAGE.key or id(m) in kept_ids],
            {m.message.header.frame_index for m in kept})


def _feed(feeder: Any, messages: Iterable[RecordedMessage], spec: ReplaySpec,
          out: _Outputs, pace_timeout_s: float = 60.0) -> None:
    """Put the recorded frames of the inputs on the bus, in the recorded order; a paced
    input after its output (:class:`ReplaySpec`); a query's recorded request is asked
    (waiting for the answer) and the reply kept under its key + the reply suffix."""
    paced = dict(spec.paced)
    for m in messages:
        if m.key not in spec.inputs:
            continue
        query = topics.QUERIES.get(m.key)
        if query is None:
            if m.key in paced and m.envelope is not None:
                out.wait_for_stamp(paced[m.key], m.envelope.stamp, pace_timeout_s)
            feeder.put_raw(m.key, m.frame)
            continue
        try:
            env, reply = feeder.query_raw(query, m.frame)
        except QueryError as exc:
            raise ReplayError(f"the replayed service refused the recorded {m.key}: "
                              f"{exc}") from exc
        out.add(m.key + topics.QUERY_REPLY_SUFFIX, env, reply)
