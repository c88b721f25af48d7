"""JSON Schema export of every message, for non-Python clients."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from schemas import wire
from schemas.envelope import SCHEMA_VERSION, Envelope
from schemas.image import CameraImage, ImageHeader
from schemas.registry import MESSAGE_TYPES

FRAMING = (wire.__doc__ or "").strip()


def message_schemas() -> dict[str, dict[str, Any]]:
    """JSON Schema of each message's ``msg`` object, plus the envelope, by name."""
    out: dict[str, dict[str, Any]] = {}
    for name, cls in MESSAGE_TYPES.items():
        if cls is CameraImage:
            schema = ImageHeader.model_json_schema()
            schema["title"] = "CameraImage"
            schema["description"] = (
                "Header of a CameraImage frame; the raw pixels follow it in the binary "
                "frame, (H, W, C) uint8 row-major, width*height*channels bytes.\n\n" + FRAMING
            )
        else:
            schema = cls.model_json_schema()
        schema["$comment"] = f"dyngrasp schema_version {SCHEMA_VERSION}, wire type {name!r}"
        out[name] = schema
    env = Envelope.model_json_schema()
    env["description"] = (env.get("description", "") + "\n\n" + FRAMING).strip()
    env["$comment"] = f"dyngrasp schema_version {SCHEMA_VERSION}"
    out["Envelope"] = env
    return out


def export(directory: Path) -> list[Path]:
    """Write ``<Name>.schema.json`` for every message into ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name, schema in message_schemas().items():
        path = directory / f"{name}.schema.json"
        path.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
        written.append(path)
    return written
