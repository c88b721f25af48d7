"""The one exception family of the wire contract."""

from __future__ import annotations


class SchemaError(Exception):
    """Base of every error raised by :mod:`schemas`."""


class EncodeError(SchemaError):
    """A message or envelope could not be encoded (wrong type, invalid field)."""


class DecodeError(SchemaError):
    """Bytes could not be decoded into the expected message.

    ``reason`` is a short machine-readable tag, one of :data:`DECODE_REASONS`, so that
    receivers can count failures per cause.
    """

    def __init__(self, reason: str, detail: str) -> None:
        if reason not in DECODE_REASONS:
            raise ValueError(f"unknown decode reason {reason!r}; valid: {DECODE_REASONS}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


DECODE_REASONS: tuple[str, ...] = (
    "not_bytes",  # input is not a bytes-like object
    "truncated",  # shorter than the frame says
    "magic",  # not a dyngrasp frame
    "frame_version",  # unknown binary framing version
    "schema_version",  # sender speaks another schema version
    "unknown_type",  # type name not in the registry
    "wrong_type",  # a valid frame of another message type
    "invalid",  # header or payload fails validation (JSON, lengths, NaN, ...)
)
