"""CSV from the API: `?format=csv` or `Accept: text/csv` on the pose and group lists.

`install_exports(app)` adds `GET /api/v1/groups` (closed view groups from the store, JSON by
default) and a thin layer that, for a GET of `/api/v1/robots`, `/api/v1/robots/{r}`,
`/api/v1/robots/{r}/poses` or `/api/v1/groups` asking for CSV, turns the route's JSON answer
into CSV with `gateway.report.exports` (the same columns as `replay --format csv`). The
routes themselves, their checks and the token are untouched: an error answer (401, 404,
422) stays JSON. What it does not do: CSV for other routes (nodes, health, the node map are
not tables of records).
"""

from __future__ import annotations

import json
import re
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from starlette.middleware.base import BaseHTTPMiddleware, RequestResponseEndpoint
from starlette.responses import Response

from gateway.api.deps import require_token
from gateway.api.models import Group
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


class CsvExport(BaseHTTPMiddleware):
    async def dispatch(self, request: Request, call_next: RequestResponseEndpoint) -> Response:
        kind = next((k for rx, k in _CSV_PATHS if rx.match(request.url.path)), None)
        if request.method != "GET" or kind is None or not wants_csv(request):
            return await call_next(request)
        response = await call_next(request)
        if response.status_code != 200:
            return response
        body = b"".join([chunk async for chunk in response.body_iterator])  # type: ignore[attr-defined]
        data: Any = json.loads(body)
        records = data if isinstance(data, list) else [data]
        return Response(to_csv(kind, records), media_type="text/csv; charset=utf-8")


def _groups_router() -> APIRouter:
    router = APIRouter(prefix="/api/v1", dependencies=[Depends(require_token)], tags=["groups"])

    @router.get("/groups", summary="Closed view groups (JSON, or CSV with ?format=csv)")
    def list_groups(
        request: Request,
        robot: Annotated[int | None, Query(description="only this signature")] = None,
        since: Annotated[float | None, Query(description="from this gateway time (s)")] = None,
        limit: Annotated[int, Query(ge=1, le=100_000)] = 1000,
    ) -> list[Group]:
        groups: list[dict[str, Any]] = request.app.state.runtime.store.groups(robot, since, limit)
        return [Group.model_validate(g) for g in groups]

    return router


def install_exports(app: FastAPI) -> None:
    """Add the groups route and CSV answers to an app made by `create_app`."""
    app.include_router(_groups_router())
    app.add_middleware(CsvExport)
