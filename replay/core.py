"""Replay of one service against a run's recorded messages (issue 19).

A run folder holds the services' command lines (``services.json``) and every message
of the run (``messages.dgrec``, :mod:`launcher.message_log`). :func:`replay` builds the
service with the command line it ran with (its own ``parser()`` and ``build(ctx)``) on
an in-memory bus, feeds it the recorded frames of its input topics in the recorded
order, collects what it publishes, and compares that with the recorded outputs of the
last episode (each output stream from its last step back of the stamps on; before the
first reset request nothing is synchronised, :func:`common.sync.after_first_reset`).
In the deterministic lockstep a stage's outputs depend on the sim-time stamps of its
inputs only, so a replay reproduces them exactly; the periodic revision reports of the
controller (sent at wall-clock times) are left out.
"""

from __future__ import annotations

import importlib
import json
import math
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.bus import MemoryNetwork
from common.faults import for_service
from common.node import ServiceContext
from common.recording import Recorder
from launcher.message_log import RecordedMessage, read_messages
from schemas import topics

__all__ = ["REPLAYABLE", "ReplayError", "ReplayResult", "ReplaySpec", "compare", "replay"]


class ReplayError(Exception):
    """A run folder or a service that cannot be replayed."""


@dataclass(frozen=True)
class ReplaySpec:
    """What a service takes and gives, as topic keys."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]


#: the services that replay from the recorded messages alone
REPLAYABLE: dict[str, ReplaySpec] = {
    "estimator": ReplaySpec(inputs=("sim/joint_state", "vision/camera_pose"),
                            outputs=("estimator/object_pose",)),
    "controller": ReplaySpec(inputs=("sim/joint_state", "planner/plan", "planner/update",
                                     "planner/progress"),
                             outputs=("controller/torque", "controller/revision_ack")),
}


@dataclass
class ReplayResult:
    """The comparison of one replay: per output key the messages compared, and the
    differences (the first ones)."""

    service: str
    compared: dict[str, int] = field(default_factory=dict)
    differences: list[str] = field(default_factory=list)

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
    """(stamp, valid, message fields) of the last episode's messages of ``key``."""
    messages = [m for m in messages if m.envelope is not None and m.message is not None]
    messages = messages[_episode_start(messages):]
    out = []
    for m in messages:
        body = m.message.model_dump()
        if key == "controller/revision_ack" and body.get("result") == "report":
            continue  # sent with every heartbeat: wall-clock times
        out.append((m.envelope.stamp, m.envelope.valid, body))
    return out


def _diff(a: Any, b: Any, path: str, atol: float) -> str | None:
    """The first place where ``b`` differs from ``a``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in a.keys() | b.keys():
            if k not in a or k not in b:
                return f"{path}.{k}: only in {'replay' if k in b else 'the recording'}"
            d = _diff(a[k], b[k], f"{path}.{k}", atol)
            if d:
                return d
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return f"{path}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = _diff(x, y, f"{path}[{i}]", atol)
            if d:
                return d
        return None
    if isinstance(a, float) and isinstance(b, float) and atol > 0:
        return None if math.isclose(a, b, rel_tol=0.0, abs_tol=atol) else \
            f"{path}: recorded {a!r}, replayed {b!r}"
    return None if a == b else f"{path}: recorded {a!r}, replayed {b!r}"


def compare(key: str, recorded: list[tuple[float, bool, Any]],
            replayed: list[tuple[float, bool, Any]], atol: float = 0.0,
            limit: int = 5, prefix: bool = False) -> list[str]:
    """The first ``limit`` differences between the recorded and replayed messages;
    ``prefix``: the recording is cut short, so the replay may give more (never fewer)."""
    out: list[str] = []
    for i, (a, b) in enumerate(zip(recorded, replayed, strict=False)):
        d = _diff(a, b, f"{key}[{i}] (stamp {a[0]:.3f} s)", atol)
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


def replay(run_dir: Path, service: str, atol: float = 0.0, settle_s: float = 3.0,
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
    messages = list(read_messages(path.with_suffix(".dgrec.gz") if cut else path))
    net = MemoryNetwork()
    run_id = "replay"
    bus, feeder = net.bus(service, run_id), net.bus("recording", run_id)
    got: dict[str, list[RecordedMessage]] = {k: [] for k in spec.outputs}
    lock = threading.Lock()
    last_output = [time.monotonic()]

    def keep(key: str):
        def on_message(env, msg) -> None:
            with lock:
                got[key].append(RecordedMessage(key, env, msg, b"", False))
                if key == spec.outputs[0]:  # (the others include heartbeat-timed ones)
                    last_output[0] = time.monotonic()
        return on_message

    for key in spec.outputs:
        feeder.subscribe(topics.TOPICS[key], keep(key))
    ctx = ServiceContext(service=service, args=args, bus=bus,
                         recorder=Recorder(service, None, ""),
                         faults=for_service(args.fault, service))
    node = main.build(ctx)
    try:
        _feed(feeder, messages, spec.inputs)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:  # until the service stops publishing
            time.sleep(0.1)
            with lock:
                if time.monotonic() - last_output[0] > settle_s:
                    break
    finally:
        close = getattr(node, "close", None)
        if close is not None:
            close()
        for fn in ctx.cleanups:
            fn()
    result = ReplayResult(service)
    recorded = {k: [m for m in messages if m.key == k] for k in spec.outputs}
    for key in spec.outputs:
        a, b = _comparable(key, recorded[key]), _comparable(key, got[key])
        result.compared[key] = len(a)
        result.differences += compare(key, a, b, atol, prefix=cut)
    return result


def _feed(feeder, messages: Iterable[RecordedMessage], inputs: tuple[str, ...]) -> None:
    """Put the recorded frames of ``inputs`` on the bus, in the recorded order."""
    for m in messages:
        if m.key in inputs:
            feeder.put_raw(m.key, m.frame)
