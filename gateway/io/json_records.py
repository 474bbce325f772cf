"""The one JSON encoding of the records the gateway streams (WebSocket, MQTT) and stores.

Compact UTF-8 JSON as Starlette's `WebSocket.send_json` writes it, except that a NaN or
infinite number becomes null, as the REST API (pydantic) sends it: `NaN` and `Infinity` are
not JSON, and strict parsers (JavaScript's JSON.parse, Node-RED) reject the whole message.

Cost: a record is encoded as it is, refusing non-finite floats; only when that refuses one
is the record walked to replace them (`_finite`) and encoded again, so the common record
(no NaN, no Infinity) costs one C-encoder pass. Both ways give the same bytes (tests/io).
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ["encode_event"]

# The strict encoder: compact, UTF-8 as is, ValueError on a non-finite float.
_STRICT = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def encode_event(event: Any) -> bytes:
    """`event` as JSON bytes; ValueError on anything else JSON cannot carry (never emits NaN
    or Infinity)."""
    try:
        text = _STRICT.encode(event)
    except ValueError:  # a NaN or infinity somewhere (or a cycle, which the walk reports)
        text = _STRICT.encode(_finite(event))
    return text.encode("utf-8")


def _finite(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (dicts, lists and tuples walked)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value
