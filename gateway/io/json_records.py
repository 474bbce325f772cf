"""The one JSON encoding of the records the gateway streams (WebSocket, MQTT) and stores.

Compact UTF-8 JSON as Starlette's `WebSocket.send_json` writes it, except that a NaN or
infinite number becomes null, as the REST API (pydantic) sends it: `NaN` and `Infinity` are
not JSON, and strict parsers (JavaScript's JSON.parse, Node-RED) reject the whole message.

Cost: a record is encoded as it is, refusing non-finite floats; only when that refuses one
is the record walked to replace them (`_finite`) and encoded again, so the common record
(no NaN, no Infinity) costs one C-encoder pass. Both ways give the same bytes (tests/io).
A record published to many consumers (the store, every WebSocket client, MQTT) is encoded
once: `EncodedRecord` carries its bytes, and `encode_event` of one returns them as they are.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any, NoReturn

__all__ = ["EncodedRecord", "encode_event"]

# The strict encoder: compact, UTF-8 as is, ValueError on a non-finite float (built once).
_strict = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode


def encode_event(event: Any) -> bytes:
    """`event` as JSON bytes; ValueError on anything else JSON cannot carry (never emits NaN
    or Infinity)."""
    if type(event) is EncodedRecord:
        return event.json
    try:
        text = _strict(event)
    except ValueError:  # a NaN or infinity somewhere
        text = _strict(_finite(event))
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


class EncodedRecord(dict[str, Any]):
    """A record and its JSON, `json` (what `encode_event` gives for it: `data` when the
    caller already has those bytes, such as the store's `add_pose`, else encoded here).
    Read-only, so the bytes always say what the dict holds: its mutators raise TypeError
    (`dict(record)` is a mutable copy)."""

    __slots__ = ("json",)

    def __init__(self, record: Mapping[str, Any], data: bytes | None = None) -> None:
        super().__init__(record)
        self.json = encode_event(record) if data is None else data

    def _refuse(self, *args: Any, **kwargs: Any) -> NoReturn:
        raise TypeError("an EncodedRecord is read-only (its JSON is fixed); copy it with dict()")

    __setitem__ = __delitem__ = __ior__ = _refuse
    clear = pop = popitem = setdefault = update = _refuse
