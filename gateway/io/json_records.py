"""The one JSON encoding of the records the gateway streams (WebSocket, MQTT).

Compact UTF-8 JSON as Starlette's `WebSocket.send_json` writes it, except that a NaN or
infinite number becomes null, as the REST API (pydantic) sends it: `NaN` and `Infinity` are
not JSON, and strict parsers (JavaScript's JSON.parse, Node-RED) reject the whole message.
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ["encode_event"]


def encode_event(event: Any) -> bytes:
    """`event` as JSON bytes; ValueError on anything else JSON cannot carry (never emits NaN
    or Infinity)."""
    return json.dumps(
        _finite(event), separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


def _finite(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (dicts, lists and tuples walked)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value
