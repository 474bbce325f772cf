"""`GET /metrics`: the health view's numbers in the Prometheus text exposition format (0.0.4).

Every number of `/api/v1/health` (gateway/api/models.py `Health`) becomes one sample, named
`wmsn_` and its path in the health record joined by `_`: `counters.timesync.stale_mappings`
is `wmsn_counters_timesync_stale_mappings_total`. Counts that only grow are counters (the
`_total` suffix); levels are gauges: every float but CPU time, every boolean (0 or 1), and
the integer levels named in `GAUGE_INTS` (queue lengths, clients, nodes, settings).
`wmsn_degraded` is 1 while health says "degraded", and `wmsn_info{version=...}` is 1. HELP
lines give the health path and the field's description where the model has one. The text is
written here by hand (no client library): one sample per line, no timestamps, names and
label values escaped as the format requires.

Behind the token like /api (a scraper sends it as a bearer token: Prometheus'
`authorization: {credentials: ...}`), so the counters say no more than /api/v1/health does
to the same clients. Not exported: strings (errors, paths), per-node records (/api/v1/nodes).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterator
from typing import Any

from fastapi import APIRouter, Depends
from fastapi.responses import PlainTextResponse
from pydantic import BaseModel

from gateway.api.deps import RuntimeDep, require_token
from gateway.api.models import Health

__all__ = ["CONTENT_TYPE", "GAUGE_INTS", "exposition", "router"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
PREFIX = "wmsn"
GAUGE_INTS = frozenset(
    {
        "process.threads",
        "service.websocket_clients",
        "counters.registry.nodes",
        "store.run",
        "store.queued",
        "store.queue_max",
        "mqtt.queued",
        "mqtt.state_pending",
        "mqtt.inflight",
        "coordinator.api_mode",
        "coordinator.api_options",
        "coordinator.baud",
        "coordinator.channel",
    }
)
COUNTER_FLOATS = frozenset({"process.cpu_s"})

_NAME_BAD = re.compile(r"[^a-zA-Z0-9_]")


def _leaves(value: Any, path: tuple[str, ...], help_: str) -> Iterator[tuple[str, Any, str]]:
    """(dotted path, value, description) of every leaf of a health record."""
    if isinstance(value, BaseModel):
        for name, info in type(value).model_fields.items():
            yield from _leaves(getattr(value, name), (*path, name), info.description or "")
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            yield from _leaves(getattr(value, f.name), (*path, f.name), "")
    else:
        yield ".".join(path), value, help_


def _escape_help(text: str) -> str:
    return text.replace("\\", "\\\\").replace("\n", "\\n")


def _escape_label(text: str) -> str:
    return text.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _number(value: float) -> str:
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(value) if isinstance(value, float) else str(value)


def exposition(health: Health) -> str:
    """The text of a scrape of `health`."""
    lines = [
        f"# HELP {PREFIX}_info the gateway's version",
        f"# TYPE {PREFIX}_info gauge",
        f'{PREFIX}_info{{version="{_escape_label(health.version)}"}} 1',
        f"# HELP {PREFIX}_degraded 1 while /api/v1/health says degraded",
        f"# TYPE {PREFIX}_degraded gauge",
        f"{PREFIX}_degraded {int(health.status == 'degraded')}",
    ]
    for path, value, description in _leaves(health, (), ""):
        if value is None or isinstance(value, str):
            continue
        if isinstance(value, bool):
            kind, number = "gauge", float(value)
        elif isinstance(value, int):
            kind, number = ("gauge" if path in GAUGE_INTS else "counter"), value
        elif isinstance(value, float):
            kind, number = ("counter" if path in COUNTER_FLOATS else "gauge"), value
        else:
            continue  # lists (warnings) are not numbers
        name = PREFIX + "_" + _NAME_BAD.sub("_", path.replace(".", "_"))
        if kind == "counter":
            name += "_total"
        text = f"/api/v1/health {path}" + (f": {description}" if description else "")
        lines += [f"# HELP {name} {_escape_help(text)}", f"# TYPE {name} {kind}"]
        lines.append(f"{name} {_number(int(number) if isinstance(value, bool) else number)}")
    return "\n".join(lines) + "\n"


router = APIRouter(dependencies=[Depends(require_token)])


@router.get(
    "/metrics",
    include_in_schema=False,  # text for scrapers, not a JSON record of the REST API
    response_class=PlainTextResponse,
)
def metrics(rt: RuntimeDep) -> PlainTextResponse:
    return PlainTextResponse(exposition(rt.health()), media_type=CONTENT_TYPE)
