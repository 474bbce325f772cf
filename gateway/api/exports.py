"""CSV from the API: `?format=csv` or `Accept: text/csv` on the pose and group lists.

`install_exports(app)` adds `GET /api/v1/groups` (closed view groups from the store, JSON by
default) and a thin layer that, for a GET of `/api/v1/robots`, `/api/v1/robots/{r}`,
`/api/v1/robots/{r}/poses` or `/api/v1/groups` asking for CSV, turns the route's JSON answer
into CSV with `gateway.report.exports` (the same columns as `replay --format csv`). The
routes themselves, their checks and the token are untouched: an error answer (401, 404,
422) stays JSON, a page's `Link` header stays. The layer is plain ASGI: a request that does not
ask for CSV passes straight through (no buffering, no extra task). Group pages are bounded
like pose pages (`limit` at most MAX_LIMIT). What it does not do: CSV for other routes (nodes,
health, the node map are not tables of records).
"""

from __future__ import annotations

import json
import re
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from gateway.api.deps import require_token
from gateway.api.models import Group
from gateway.api.robots import MAX_LIMIT
from gateway.report.exports import to_csv

_CSV_PATHS = (
    (re.compile(r"^/api/v1/robots(/\d+(/poses)?)?$"), "pose"),
    (re.compile(r"^/api/v1/groups$"), "group"),
)


def wants_csv(request: Request) -> bool:
    """`?format=csv`, or an Accept header naming text/csv before any JSON type."""
    if request.query_params.get("format") == "csv":
        return True
    accept = request.headers.get("accept", "")
    types = [t.split(";")[0].strip() for t in accept.split(",")]
    if "text/csv" not in types:
        return False
    json_at = [i for i, t in enumerate(types) if t in ("application/json", "*/*")]
    return not json_at or types.index("text/csv") < min(json_at)


class CsvExport:
    """ASGI middleware: the JSON answer of a record route, as CSV when the request asks."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = None
        if scope["type"] == "http" and scope["method"] == "GET":
            kind = next((k for rx, k in _CSV_PATHS if rx.match(scope["path"])), None)
        if kind is None or not wants_csv(Request(scope)):
            await self.app(scope, receive, send)
            return
        start: Message = {}
        chunks: list[bytes] = []

        async def keep(message: Message) -> None:
            if message["type"] == "http.response.start":
                start.update(message)
            elif message["type"] == "http.response.body":
                chunks.append(message.get("body", b""))

        await self.app(scope, receive, keep)
        body = b"".join(chunks)
        if start.get("status") != 200:
            await send(start)
            await send({"type": "http.response.body", "body": body})
            return
        data: Any = json.loads(body)
        records = data if isinstance(data, list) else [data]
        headers = {k.decode(): v.decode() for k, v in start.get("headers", []) if k == b"link"}
        csv = Response(to_csv(kind, records), media_type="text/csv; charset=utf-8", headers=headers)
        await csv(scope, receive, send)


def _groups_router() -> APIRouter:
    router = APIRouter(prefix="/api/v1", dependencies=[Depends(require_token)], tags=["groups"])

    @router.get("/groups", summary="Closed view groups (JSON, or CSV with ?format=csv)")
    def list_groups(
        request: Request,
        robot: Annotated[int | None, Query(description="only this signature")] = None,
        since: Annotated[float | None, Query(description="from this gateway time (s)")] = None,
        limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = MAX_LIMIT,
    ) -> list[Group]:
        groups: list[dict[str, Any]] = request.app.state.runtime.store.groups(robot, since, limit)
        return [Group.model_validate(g) for g in groups]

    return router


def install_exports(app: FastAPI) -> None:
    """Add the groups route and CSV answers to an app made by `create_app`."""
    app.include_router(_groups_router())
    app.add_middleware(CsvExport)
