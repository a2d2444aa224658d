"""The one wire encoding: JSON (orjson) described by a JSON Schema per message type.

Chosen by measurement (bench/encoding.py, docs/bus.md): at 50 Hz with ~1 kB messages
the encode/decode cost is a few µs, MCAP stores `jsonschema` + `json` natively and
Foxglove renders it without generated code, and a payload stays readable in a terminal.
"""

from __future__ import annotations

import functools
from typing import Any, TypeVar

import orjson

from bus.errors import ConfigError, DecodeError
from bus.records import build, json_schema, to_builtin

M = TypeVar("M")
ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
_OPTS = orjson.OPT_SERIALIZE_NUMPY


def encode(msg: Any) -> bytes:
    """Serialise a message dataclass to JSON bytes (non-finite numbers become null)."""
    try:
        # orjson walks dataclasses and C-ordered numpy arrays itself: 4-6x faster than building dicts first.
        return orjson.dumps(msg, option=_OPTS)
    except orjson.JSONEncodeError:  # e.g. a non-contiguous array view: make it plain data first
        return orjson.dumps(to_builtin(msg), option=_OPTS)


def decode(msg_type: type[M], payload: bytes | bytearray | memoryview) -> M:
    """Parse and validate a payload; raises DecodeError naming the first thing wrong."""
    try:
        data = orjson.loads(bytes(payload))
    except orjson.JSONDecodeError as exc:
        raise DecodeError(f"{msg_type.__name__}: not valid JSON ({exc})") from None
    try:
        return build(msg_type, data, msg_type.__name__)
    except ConfigError as exc:
        raise DecodeError(str(exc)) from None


@functools.cache
def schema_bytes(msg_type: type) -> bytes:
    """The JSON Schema of a message type, as MCAP's schema record carries it."""
    schema = json_schema(msg_type) | {"title": f"locokit.{msg_type.__name__}"}
    return orjson.dumps(schema)
