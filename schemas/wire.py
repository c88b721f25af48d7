"""Binary framing of messages, encode and decode with version and type checks.

Frame layout (little-endian)::

    offset  size  field
    0       4     magic b"DGRP"
    4       1     frame format version (FRAME_VERSION)
    5       1     L: length of the type name
    6       2     schema version (uint16, SCHEMA_VERSION)
    8       4     J: length of the JSON header (uint32)
    12      L     type name, ASCII (e.g. "JointState")
    12+L    J     JSON header, UTF-8, compact:
                  {"stamp":..,"seq":..,"source":..,"valid":..,"msg":{...}}
    12+L+J  ...   blob: raw pixel bytes for CameraImage (msg is the ImageHeader,
                  blob length must be width*height*channels); empty for every other type

Type and versions sit in the fixed prefix so a receiver rejects a foreign frame before
parsing any JSON.
"""

from __future__ import annotations

import math
import struct
from functools import cache
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ValidationError, create_model

from schemas.envelope import SCHEMA_VERSION, Envelope
from schemas.errors import DecodeError, EncodeError
from schemas.image import CameraImage, ImageHeader
from schemas.registry import MESSAGE_TYPES
from schemas.types import WireModel

MAGIC = b"DGRP"
FRAME_VERSION = 1
PREFIX = struct.Struct("<4sBBHI")
MAX_HEADER_BYTES = 16 * 1024 * 1024
#: What bad input data can raise below the explicit checks: ``ValueError`` (pydantic's
#: ``ValidationError``, ``UnicodeDecodeError``, numpy shape errors), ``ArithmeticError``
#: (overflow in a validator's arithmetic) and ``struct.error``. :func:`decode` turns
#: these into :class:`DecodeError`; nothing else is a property of the frame.
MALFORMED_ERRORS: tuple[type[Exception], ...] = (ValueError, ArithmeticError, struct.error)

T = TypeVar("T")


@cache
def _body_model(payload_cls: type[BaseModel]) -> type[BaseModel]:
    """The JSON header model: envelope fields (no version, it is in the prefix) + msg."""
    fields: dict[str, Any] = {
        name: (info.annotation, info)
        for name, info in Envelope.model_fields.items()
        if name != "schema_version"
    }
    fields["msg"] = (payload_cls, ...)
    return create_model(f"{payload_cls.__name__}Body", __base__=WireModel, **fields)


def _check_envelope(stamp: float, seq: int, source: str, valid: bool) -> None:
    if not isinstance(stamp, (int, float)) or isinstance(stamp, bool) or not math.isfinite(stamp):
        raise EncodeError(f"stamp must be a finite number, got {stamp!r}")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise EncodeError(f"seq must be a non-negative int, got {seq!r}")
    if not isinstance(source, str) or not 1 <= len(source) <= 128:
        raise EncodeError(f"source must be a non-empty str (<= 128 chars), got {source!r}")
    if not isinstance(valid, bool):
        raise EncodeError(f"valid must be a bool, got {valid!r}")


def encode(msg: Any, *, stamp: float, seq: int, source: str, valid: bool = True) -> bytes:
    """Encode ``msg`` with its envelope into one frame.

    Raises :class:`EncodeError` for an unregistered type or invalid envelope fields.
    """
    name = type(msg).__name__
    if MESSAGE_TYPES.get(name) is not type(msg):
        raise EncodeError(f"{type(msg)!r} is not a registered message type")
    _check_envelope(stamp, seq, source, valid)
    if isinstance(msg, CameraImage):
        payload: BaseModel = msg.header
        blob: Any = np.ascontiguousarray(msg.pixels).data
    else:
        payload, blob = msg, b""
    body = _body_model(type(payload)).model_construct(
        stamp=float(stamp), seq=seq, source=source, valid=valid, msg=payload
    )
    try:
        header = body.model_dump_json().encode()
    except Exception as exc:  # pydantic serialisation of a mutated, invalid message
        raise EncodeError(f"cannot serialise {name}: {exc}") from exc
    type_bytes = name.encode("ascii")
    prefix = PREFIX.pack(MAGIC, FRAME_VERSION, len(type_bytes), SCHEMA_VERSION, len(header))
    return b"".join((prefix, type_bytes, header, blob))


def peek_type(data: bytes) -> str:
    """Type name of a frame, after checking magic and versions."""
    return _parse_prefix(_as_view(data))[0]


def _as_view(data: Any) -> memoryview:
    try:
        view = memoryview(data)
    except TypeError:
        raise DecodeError("not_bytes", f"expected bytes-like, got {type(data).__name__}") from None
    if view.ndim != 1 or view.itemsize != 1:
        try:
            view = view.cast("B")
        except TypeError:
            raise DecodeError("not_bytes", "buffer is not C-contiguous") from None
    return view


def _parse_prefix(view: memoryview) -> tuple[str, int, int]:
    """Check the fixed prefix; return (type name, start of header, header length)."""
    if len(view) < PREFIX.size:
        raise DecodeError("truncated", f"{len(view)} bytes, shorter than the frame prefix")
    magic, frame_version, type_len, schema_version, header_len = PREFIX.unpack_from(view)
    if magic != MAGIC:
        raise DecodeError("magic", f"bad magic {magic!r}")
    if frame_version != FRAME_VERSION:
        raise DecodeError("frame_version", f"frame version {frame_version} != {FRAME_VERSION}")
    if schema_version != SCHEMA_VERSION:
        raise DecodeError(
            "schema_version", f"schema version {schema_version} != {SCHEMA_VERSION}"
        )
    start = PREFIX.size + type_len
    if header_len > MAX_HEADER_BYTES or len(view) < start + header_len:
        raise DecodeError("truncated", "frame shorter than its type name and header")
    try:
        name = bytes(view[PREFIX.size : start]).decode("ascii")
    except UnicodeDecodeError:
        raise DecodeError("unknown_type", "type name is not ASCII") from None
    return name, start, header_len


def decode(data: Any, expected_type: type[T] | None = None) -> tuple[Envelope, T]:
    """Decode a frame into ``(envelope, message)``.

    With ``expected_type`` a frame of any other type is rejected. Every failure caused
    by the input raises :class:`DecodeError`; an error of another kind (a bug in the
    decoder or in a model, e.g. a ``TypeError`` or ``KeyError``) propagates, so that it
    is not counted as a malformed frame. A decoded image's pixels are a read-only view
    into ``data``.
    """
    try:
        return _decode(_as_view(data), expected_type)
    except DecodeError:
        raise
    except MALFORMED_ERRORS as exc:  # bad data the explicit checks did not name
        raise DecodeError("invalid", f"{type(exc).__name__}: {exc}") from exc


def _decode(view: memoryview, expected_type: type[T] | None) -> tuple[Envelope, T]:
    name, start, header_len = _parse_prefix(view)
    cls = MESSAGE_TYPES.get(name)
    if cls is None:
        raise DecodeError("unknown_type", f"unknown message type {name!r}")
    if expected_type is not None and cls is not expected_type:
        raise DecodeError("wrong_type", f"expected {expected_type.__name__}, got {name}")
    payload_cls = ImageHeader if cls is CameraImage else cls
    header = view[start : start + header_len]
    blob_start = start + header_len
    try:
        body: Any = _body_model(payload_cls).model_validate_json(header.tobytes())
    except ValidationError as exc:
        raise DecodeError("invalid", f"{name}: {_short(exc)}") from None
    envelope = Envelope.model_construct(
        schema_version=SCHEMA_VERSION,
        stamp=body.stamp,
        seq=body.seq,
        source=body.source,
        valid=body.valid,
    )
    blob_len = len(view) - blob_start
    if cls is CameraImage:
        h: ImageHeader = body.msg
        if blob_len != h.nbytes:
            raise DecodeError(
                "invalid", f"image blob is {blob_len} bytes, header says {h.nbytes}"
            )
        pixels = np.frombuffer(view, dtype=np.uint8, count=h.nbytes, offset=blob_start)
        pixels = pixels.reshape(h.height, h.width, h.channels)
        return envelope, CameraImage(header=h, pixels=pixels)  # type: ignore[return-value]
    if blob_len != 0:
        raise DecodeError("invalid", f"{name} frame has {blob_len} trailing bytes")
    return envelope, body.msg


def _short(exc: ValidationError) -> str:
    errs = exc.errors(include_url=False, include_input=False)
    first = errs[0] if errs else {"loc": (), "msg": str(exc)}
    loc = ".".join(str(p) for p in first.get("loc", ()))
    more = f" (+{len(errs) - 1} more)" if len(errs) > 1 else ""
    return f"{loc}: {first.get('msg')}{more}"
