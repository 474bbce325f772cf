"""The FastAPI application: REST under /api/v1, a WebSocket stream, and the dashboard.

One router per resource; the running gateway reaches them through the `Runtime`
dependency (gateway/api/runtime.py), so tests can run the app over any runtime.
When a token is configured every /api route and /metrics require `Authorization: Bearer
<token>` (the WebSocket takes `?token=`). The outermost layer, `HttpGuard` (gateway/api/
guards.py), checks Host, Origin, the token and the body size before any route or body parsing
runs; error answers are declared in the OpenAPI schema (`ErrorDetail`, `ValidationErrors`).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import math
from collections.abc import Collection
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Body, Depends, FastAPI, HTTPException, WebSocket
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from starlette.websockets import WebSocketDisconnect

from gateway import __version__
from gateway.api.deps import RuntimeDep, require_token
from gateway.api.docs import install_docs
from gateway.api.exports import install_exports
from gateway.api.guards import (
    ANY_HOST,
    MAX_BODY_BYTES,
    HttpGuard,
    declare_errors,
    error_response,
)
from gateway.api.metrics import router as metrics_router
from gateway.api.models import (
    CamerasDocument,
    Health,
    Measurements,
    Node,
    NodeMap,
    NodeMapRequest,
    NodeMapStatus,
)
from gateway.api.robots import router as robots
from gateway.api.runtime import Runtime
from gateway.io.json_records import encode_event

STATIC = Path(__file__).resolve().parent / "static"


NodeId = Annotated[int, PathParam(ge=1, le=254, description="node id")]

PREDICTION_MAX_HZ = 50.0  # the WebSocket's `predict_hz` at most
PREDICTION_MAX_AGE_S = 10.0  # no now-cast streamed for a robot whose newest pose is older


def _prediction_rate(text: str | None) -> float | str:
    """The WebSocket's `predict_hz` query parameter: 0 (absent: no predictions), a rate in
    (0, PREDICTION_MAX_HZ], or the sentence saying why it is refused."""
    if text is None:
        return 0.0
    try:
        hz = float(text)
    except ValueError:
        hz = math.nan
    if not 0.0 <= hz <= PREDICTION_MAX_HZ:  # NaN fails too
        return f"predict_hz={text!r}: a rate in Hz from 0 to {PREDICTION_MAX_HZ:g} is needed"
    return hz


# --- routers -------------------------------------------------------------------------------
nodes = APIRouter(prefix="/nodes", tags=["nodes"])


@nodes.get("", summary="Every node with link and clock statistics")
def list_nodes(rt: RuntimeDep) -> list[Node]:
    return rt.nodes()


@nodes.get("/{node}", summary="One node", responses={404: error_response("node not known")})
def get_node(node: NodeId, rt: RuntimeDep) -> Node:
    for n in rt.nodes():
        if n.node == node:
            return n
    raise HTTPException(404, f"node {node} is not known")


calibration = APIRouter(tags=["calibration"])


@calibration.get(
    "/nodemap",
    summary="The node map: where every node stands and faces",
    responses={404: error_response("no node map yet")},
)
def get_nodemap(rt: RuntimeDep) -> NodeMap:
    nm = rt.nodemap()
    if nm is None:
        raise HTTPException(404, _no_nodemap_yet(rt.nodemap_status()))
    return nm


def _no_nodemap_yet(status: NodeMapStatus) -> str:
    """One sentence: why there is no node map, from what the gateway holds."""
    got = status.received
    if got.nodes == 0:
        return "no node map yet: no ranging or vision measurements received"
    held = (
        f"no node map yet: received ranges of {got.ranged_pairs} node pairs from "
        f"{got.ranged_nodes} nodes and {got.sightings} vision sightings ({got.nodes} nodes)"
    )
    if status.computing:
        return f"{held}; the first map is being computed"
    if status.last_error is not None:
        return f"{held}; the last computation gave no map: {status.last_error}"
    if got.ranged_nodes < 3:
        return f"{held}; a map needs ranges from at least 3 nodes"
    if not status.auto:
        return f"{held}; POST /api/v1/nodemap computes one (nodemap.auto is off)"
    return f"{held}; the map is computed by itself ({status.rule})"


@calibration.get(
    "/nodemap/measurements", summary="MEAS.json of the ranging and vision rounds received"
)
def get_measurements(rt: RuntimeDep) -> Measurements:
    return rt.measurements()


@calibration.post(
    "/nodemap",
    summary="Recompute the node map from the kept measurements",
    responses={409: error_response("too few measurements for a node map")},
)
def post_nodemap(
    rt: RuntimeDep,
    body: Annotated[
        NodeMapRequest | None, Body(description="optional: an empty body takes the defaults")
    ] = None,
) -> NodeMap:
    try:
        return rt.recompute_nodemap((body or NodeMapRequest.model_validate({})).method)
    except ValueError as exc:
        raise HTTPException(409, str(exc)) from None


@calibration.get(
    "/cameras",
    summary="The calibrated cameras in use",
    responses={404: error_response("started without --cameras")},
)
def get_cameras(rt: RuntimeDep) -> CamerasDocument:
    cams = rt.cameras()
    if cams is None:
        raise HTTPException(404, "no cameras loaded: start the gateway with --cameras CAMERAS.json")
    return cams


health = APIRouter(tags=["health"])


@health.get("/health", summary="Liveness, link state and counters of every drop")
def get_health(rt: RuntimeDep) -> Health:
    return rt.health()


# --- app --------------------------------------------------------------------------------
def create_app(
    runtime: Runtime,
    token: str | None = None,
    *,
    max_body_bytes: int = MAX_BODY_BYTES,
    allowed_hosts: Collection[str] = (ANY_HOST,),
) -> FastAPI:
    """The app over `runtime`. `allowed_hosts`: the host names Host and Origin may name
    (gateway/api/guards.py `allowed_host_names`; the service passes http.allowed_hosts),
    "*" (the default here, for tests over other transports) accepts any."""
    app = FastAPI(
        title="wmsn-gateway",
        version=__version__,
        description="Robot poses and the node map of a wireless multimedia sensor network.",
    )
    app.state.runtime = runtime
    app.state.token = token
    api = APIRouter(prefix="/api/v1", dependencies=[Depends(require_token)])
    for router in (robots, nodes, calibration, health):
        api.include_router(router)
    app.include_router(api)

    @app.websocket("/api/v1/ws")
    async def stream(ws: WebSocket) -> None:
        """Every live event as JSON: {"type": "pose"|"group"|"node"|"nodemap", ...}; with
        `?predict_hz=R` also each robot's now-cast R times a second ({"type": "prediction"},
        docs/cameras.md)."""
        if token is not None and not hmac.compare_digest(
            ws.query_params.get("token", "").encode(), token.encode()
        ):
            await ws.close(code=4401, reason="missing or wrong token")
            return
        await ws.accept()
        hz = _prediction_rate(ws.query_params.get("predict_hz"))
        if isinstance(hz, str):
            await ws.close(code=1008, reason=hz)  # policy violation, with the sentence
            return
        queue = runtime.subscribe()

        async def pump() -> None:
            while True:  # no NaN or Infinity: the encoding MQTT uses (gateway/io/json_records.py)
                await ws.send_text(encode_event(await queue.get()).decode("utf-8"))

        async def until_closed() -> None:
            # Clients send nothing we use, but reading is how a close is noticed while no
            # event is flowing; without it the handler would sit in queue.get() forever and
            # hold up the server's shutdown. Any message, text or binary, is read and ignored.
            while True:
                message = await ws.receive()
                if message["type"] == "websocket.disconnect":
                    return

        async def predictions(period: float) -> None:
            # The now-cast between fused poses, through the client's own queue so that one
            # task alone writes to the socket; dropped (not counted) when the client lags.
            while True:
                await asyncio.sleep(period)
                for robot in runtime.store.robots():
                    p = runtime.predict(robot)
                    if p is not None and p.age_s <= PREDICTION_MAX_AGE_S:
                        with contextlib.suppress(asyncio.QueueFull):
                            queue.put_nowait(p.model_dump(mode="json"))

        tasks = [asyncio.ensure_future(pump()), asyncio.ensure_future(until_closed())]
        if hz:
            tasks.append(asyncio.ensure_future(predictions(1.0 / hz)))
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                    await task
            runtime.unsubscribe(queue)
            with contextlib.suppress(RuntimeError, WebSocketDisconnect):
                await ws.close()

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    install_docs(app)  # /docs and /redoc from vendored files
    install_exports(app)  # /api/v1/groups, CSV answers
    app.include_router(metrics_router)  # /metrics, Prometheus text
    declare_errors(app)  # 400/401/403/413/422 in the OpenAPI schema, 422 answers typed
    # added last, so outermost: nothing reads a body before these checks
    app.add_middleware(
        HttpGuard, token=token, max_body_bytes=max_body_bytes, allowed_hosts=allowed_hosts
    )
    return app
