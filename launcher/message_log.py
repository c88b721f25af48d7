"""The run's messages on disk (issue 19): every message of the run as it went over the
wire, in the order the launcher's session received it.

``runs/<id>/messages.dgrec``: the line ``DGREC 1\\n``, then one record per message::

    u16  K   length of the key (the topic, relative to ``dyngrasp/<run_id>/``)
    K        the key, UTF-8
    u8       flags: 1 = the pixel blob of an image was left out
    u32  N   length of the frame
    N        the frame (schemas.wire: envelope with the sim-time stamp, type, message)

Camera images are recorded only with ``images=True`` (a 1024^2 frame is 3 MB, 10 per
second of sim time): without it the recorder does not subscribe to them at all, so it
costs no image delivery (their measurements, one per frame, carry the frame's stamps).
Every other topic of :data:`schemas.topics.TOPICS` is recorded, and the launcher's
queries (reset, plan, move and view requests, :meth:`MessageRecorder.record`, the bus's
``query_tap``): a request under its key when it is sent, its reply under the key +
:data:`schemas.topics.QUERY_REPLY_SUFFIX` when it is taken. The callback only queues
the bytes; a writer thread writes them. :func:`read_messages` reads a file back,
decoding the envelope of each frame.
"""

from __future__ import annotations

import gzip
import json
import queue
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from launcher.errors import LaunchError
from schemas import topics
from schemas.envelope import Envelope
from schemas.errors import DecodeError
from schemas.wire import PREFIX, decode

__all__ = ["MAGIC_LINE", "MessageRecorder", "RecordedMessage", "frame_head", "read_messages",
           "write_messages"]

MAGIC_LINE = b"DGREC 1\n"
_HEAD = struct.Struct("<H")
_BODY = struct.Struct("<BI")
_NO_PIXELS = 1


def strip_pixels(frame: bytes) -> bytes:
    """An image frame without its pixel blob (prefix, type and JSON header only)."""
    _magic, _fv, name_len, _sv, header_len = PREFIX.unpack_from(frame, 0)
    return frame[:PREFIX.size + name_len + header_len]


class MessageRecorder:
    """Records every message under ``prefix`` of a Zenoh session into ``path``."""

    def __init__(self, session: Any, prefix: str, path: Path, images: bool = False) -> None:
        self.path = Path(path)
        self.prefix = prefix.rstrip("/") + "/"
        self.images = images
        self.counters = {"messages": 0, "bytes": 0, "images_without_pixels": 0}
        self._queue: queue.SimpleQueue[tuple[str, bytes] | None] = queue.SimpleQueue()
        self._file = self.path.open("wb")
        self._file.write(MAGIC_LINE)
        self._writer = threading.Thread(target=self._write, daemon=True, name="message log")
        self._writer.start()
        # one subscription per topic of the registry: the camera images (3 MB each at
        # 1024^2) are not even received unless asked for
        self._subs = [session.declare_subscriber(self.prefix + spec.pattern, self._on_sample)
                      for spec in topics.TOPICS.values()
                      if images or spec.key != topics.IMAGE.key]

    def record(self, key: str, frame: bytes) -> None:
        """Record one frame under ``key`` (relative to the run's prefix), in order with the
        subscribed messages: the bus's ``query_tap`` for queries."""
        self._queue.put((key, bytes(frame)))

    def _on_sample(self, sample: Any) -> None:
        try:
            key = str(sample.key_expr)[len(self.prefix):]
            self._queue.put((key, sample.payload.to_bytes()))
        except Exception:  # recording must never disturb the session
            pass

    def _write(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            key, frame = item
            flags = 0
            if not self.images and key.endswith("sim/image"):
                try:
                    frame, flags = strip_pixels(frame), _NO_PIXELS
                    self.counters["images_without_pixels"] += 1
                except struct.error:
                    pass
            k = key.encode()
            self._file.write(_HEAD.pack(len(k)) + k + _BODY.pack(flags, len(frame)) + frame)
            self.counters["messages"] += 1
            self.counters["bytes"] += len(frame)

    def close(self) -> None:
        """Stop recording, write what is queued, close the file."""
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._queue.put(None)
        self._writer.join(timeout=30.0)
        self._file.close()


@dataclass(frozen=True)
class RecordedMessage:
    """One recorded message: its key, envelope (None: undecodable) and frame."""

    key: str
    envelope: Envelope | None
    message: Any
    frame: bytes
    pixels_left_out: bool


def read_messages(path: Path, decode_messages: bool = True) -> Iterator[RecordedMessage]:
    """The records of a ``messages.dgrec`` file (``.gz``: gzip-compressed), in order; an
    image without pixels has ``message`` None (its envelope is still read)."""
    path = Path(path)
    data = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
    if not data.startswith(MAGIC_LINE):
        raise LaunchError(f"{path} is not a message recording (no {MAGIC_LINE!r})")
    i = len(MAGIC_LINE)
    while i < len(data):
        (klen,) = _HEAD.unpack_from(data, i)
        i += _HEAD.size
        key = data[i:i + klen].decode()
        i += klen
        flags, n = _BODY.unpack_from(data, i)
        i += _BODY.size
        frame = data[i:i + n]
        i += n
        env, msg = None, None
        if decode_messages and not flags & _NO_PIXELS:
            try:
                env, msg = decode(frame)
            except DecodeError:
                pass
        elif flags & _NO_PIXELS:
            env = _envelope_only(frame)
        yield RecordedMessage(key, env, msg, frame, bool(flags & _NO_PIXELS))


def frame_head(frame: bytes) -> tuple[int, dict[str, Any]] | None:
    """(schema version, JSON head: envelope fields and ``msg``) of a frame, read without
    its blob (an image whose pixels were left out); None when unreadable."""
    try:
        _magic, _fv, name_len, version, header_len = PREFIX.unpack_from(frame, 0)
        start = PREFIX.size + name_len
        return version, json.loads(frame[start:start + header_len])
    except (ValueError, struct.error):
        return None


def _envelope_only(frame: bytes) -> Envelope | None:
    """The envelope of an image frame whose pixels were left out."""
    got = frame_head(frame)
    try:
        version, head = got  # type: ignore[misc]
        return Envelope(schema_version=version, stamp=head["stamp"], seq=head["seq"],
                        source=head["source"], valid=head.get("valid", True))
    except (TypeError, KeyError, ValueError):
        return None


def write_messages(path: Path, messages: list[RecordedMessage]) -> None:
    """Write records in the format of :class:`MessageRecorder` (``.gz``: compressed)."""
    out = bytearray(MAGIC_LINE)
    for m in messages:
        k = m.key.encode()
        flags = _NO_PIXELS if m.pixels_left_out else 0
        out += _HEAD.pack(len(k)) + k + _BODY.pack(flags, len(m.frame)) + m.frame
    path = Path(path)
    path.write_bytes(gzip.compress(bytes(out), 9) if path.suffix == ".gz" else bytes(out))
