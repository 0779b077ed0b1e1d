"""Foxglove's view of the project's messages: JSON bodies with a JSON schema per channel.

Foxglove cannot decode msgpack, so `hgcr log export --foxglove` and the live bridge of
`hgcr dashboard` turn each message into JSON the same way (one place, so a file and a live run show
the same channels and schemas): camera frames become ``foxglove.CompressedImage``, every other kind
``hgcr.<kind>`` with its fields (arrays as lists, bytes as base64, NaN as null) and ``kind``.
"""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

FOXGLOVE_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


def jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode()
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and value != value:
        return None
    return value


def schema_of(value: Any) -> dict[str, Any]:
    """A JSON schema describing an exported value (arrays of numbers, nested objects)."""
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float):
        return {"type": "number"}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, list):
        return {"type": "array", "items": schema_of(value[0]) if value else {}}
    if isinstance(value, dict):
        return {"type": "object", "properties": {k: schema_of(v) for k, v in value.items()}}
    return {}


def foxglove_message(msg: Any, log_time_ns: int) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """(schema name, JSON schema, JSON body) of one decoded message."""
    import msgspec

    from common.bus.messages import CameraFrame, kind_name

    if isinstance(msg, CameraFrame):
        body = {"timestamp": {"sec": log_time_ns // 10**9, "nsec": log_time_ns % 10**9},
                "frame_id": msg.cam, "data": jsonable(msg.data), "format": msg.format}
        return "foxglove.CompressedImage", FOXGLOVE_IMAGE_SCHEMA, body
    body = jsonable(msgspec.structs.asdict(msg))
    body["kind"] = kind_name(type(msg))
    return f"hgcr.{kind_name(type(msg))}", {"type": "object", **schema_of(body)}, body
