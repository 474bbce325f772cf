"""The robots resource: every robot's latest pose, one robot's, and its pose history in pages.

What it guarantees. `/robots` and `/robots/{robot}` answer from the store's memory (the current
run's newest pose of each robot): their cost does not grow with the history. The history
`/robots/{robot}/poses` is a bounded page: newest first by default (`order=asc` for oldest
first), `limit` 1..MAX_LIMIT poses (default DEFAULT_LIMIT), in the order of the key
(t_wall, id) of gateway/io/store.py. When more poses match, the answer carries the next page's
address in a `Link: <...>; rel="next"` header (RFC 8288); it is the same query with `before=`
(newest first) or `after=` (oldest first) set to the last pose's cursor, so following `next`
until it is absent returns every matching pose exactly once, even while new poses arrive (they
are newer than the first page: a client that wants them asks again from the top, or with
`after=` the first page's newest cursor and `order=asc`). The body stays a JSON list of poses.

Bounds: `since`/`until` are gateway time (s) of the current run; `since_wall`/`until_wall` UTC
seconds since 1970 (the poses' `t_wall`), which alone search every run. Every parameter is
checked before the store is asked: a bad one is a 422 whose `detail[].loc` names it. Pose
bodies go out as the store keeps them (the same JSON as the WebSocket's), not re-validated per
request, and the latest poses are answered on the event loop (microseconds, no thread hop):
that is what keeps the API cheap for the process that also runs the pipeline. History reads
run on at most HISTORY_READERS threads.

What it does not do: counts or totals (a count would be a scan), other robots in one call.
"""

from __future__ import annotations

from functools import partial
from typing import Annotated, Any, Literal, NoReturn

import anyio
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response

from gateway.api.deps import RuntimeDep
from gateway.api.guards import error_response
from gateway.api.models import Pose, PosePrediction
from gateway.io.store import Cursor

__all__ = ["DEFAULT_LIMIT", "MAX_LIMIT", "router"]

DEFAULT_LIMIT = 100  # poses per page unless `limit` says
MAX_LIMIT = 1000  # the largest page: about 300 KB of JSON
HISTORY_READERS = 4  # threads reading history at once; more requests wait on the event loop

# At most HISTORY_READERS threads (not the 40 of the default thread pool) take the interpreter
# lock from the event loop, which also runs the pipeline and the WebSocket.
_READERS = anyio.CapacityLimiter(HISTORY_READERS)

# Path and query numbers the store can hold: anything else is a 422 naming the parameter, not
# a 500 from SQLite (an id beyond int64) or a silent answer (since=nan).
RobotId = Annotated[
    int,
    PathParam(ge=1, le=2**31 - 1, description="robot id (the helmet's signature; docs/cameras.md)"),
]
Seconds = Annotated[float | None, Query(allow_inf_nan=False)]
CursorText = Annotated[
    str | None,
    Query(
        max_length=64,
        description="a cursor from a `Link` header's next page: T_ID (wall time, store id)",
    ),
]

router = APIRouter(prefix="/robots", tags=["robots"])


@router.get("", summary="Latest pose of every robot")
async def list_robots(rt: RuntimeDep) -> list[Pose]:
    out = []
    for robot in rt.store.robots():
        pose = rt.store.latest_pose(robot)
        if pose is not None:
            out.append(Pose.model_validate(pose))
    return out


@router.get(
    "/{robot}",
    summary="Latest pose of one robot",
    responses={404: error_response("no pose of this robot in the current run")},
)
async def get_robot(robot: RobotId, rt: RuntimeDep) -> Pose:
    pose = rt.store.latest_pose(robot)
    if pose is None:
        raise HTTPException(404, f"no pose of robot {robot} yet")
    return Pose.model_validate(pose)


@router.get(
    "/{robot}/now",
    summary="Now-cast: the robot's tracked position predicted to the current time",
    responses={404: error_response("no track of this robot (no fused pose yet, or no fusion)")},
)
async def robot_now(robot: RobotId, rt: RuntimeDep) -> PosePrediction:
    prediction = rt.predict(robot)
    if prediction is None:
        raise HTTPException(404, f"no track of robot {robot} to predict from yet")
    return prediction


@router.get(
    "/{robot}/poses",
    summary="Pose history of one robot, in pages",
    response_model=list[Pose],
    responses={
        200: {
            "description": 'One page of poses. A `Link` header with rel="next" gives the '
            "next page when more match.",
            "headers": {"Link": {"description": 'RFC 8288: <url>; rel="next"', "schema": {}}},
        }
    },
)
async def robot_poses(
    robot: RobotId,
    rt: RuntimeDep,
    request: Request,
    since: Annotated[Seconds, Query(description="from this gateway time (s), current run")] = None,
    until: Annotated[Seconds, Query(description="up to this gateway time (s), current run")] = None,
    since_wall: Annotated[
        Seconds, Query(ge=0, description="from this UTC time (s since 1970), any run")
    ] = None,
    until_wall: Annotated[
        Seconds, Query(ge=0, description="up to this UTC time (s since 1970), any run")
    ] = None,
    before: CursorText = None,
    after: CursorText = None,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT, description="poses per page")] = DEFAULT_LIMIT,
    order: Annotated[
        Literal["desc", "asc"], Query(description="desc: newest first; asc: oldest first")
    ] = "desc",
) -> Response:
    _ordered("until", until, "since", since)
    _ordered("until_wall", until_wall, "since_wall", since_wall)
    read = partial(
        rt.store.pose_page,
        robot,
        since,
        until,
        limit,
        since_wall=since_wall,
        until_wall=until_wall,
        before=_cursor("before", before),
        after=_cursor("after", after),
        order=order,
    )
    page = await anyio.to_thread.run_sync(read, limiter=_READERS)
    headers = {}
    if page.next is not None:
        key = "before" if order == "desc" else "after"
        url = request.url.include_query_params(**{key: str(page.next)})
        headers["Link"] = f'<{url}>; rel="next"'
    body = "[" + ",".join(page.bodies) + "]"
    return Response(body.encode("utf-8"), media_type="application/json", headers=headers)


def _ordered(late: str, late_value: float | None, early: str, early_value: float | None) -> None:
    if late_value is not None and early_value is not None and late_value < early_value:
        _invalid(late, late_value, f"{late} ({late_value}) is before {early} ({early_value})")


def _cursor(name: str, text: str | None) -> Cursor | None:
    if text is None:
        return None
    try:
        return Cursor.parse(text)
    except ValueError as exc:
        _invalid(name, text, str(exc))


def _invalid(name: str, value: Any, message: str) -> NoReturn:
    """A 422 in FastAPI's own form (`detail[].loc` names the query parameter)."""
    raise RequestValidationError(
        [{"type": "value_error", "loc": ("query", name), "msg": message, "input": value}]
    )
