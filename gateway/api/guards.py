"""The HTTP edge: what the API refuses before a route (or FastAPI's body parsing) runs.

`HttpGuard` is a pure ASGI middleware, the outermost layer of the app made by `create_app`.
For every HTTP request, in this order, each refusal one sentence as `{"detail": "..."}`:

1. Host (400): the Host header must name an allowed host (`allowed_host_names`, setting
   `http.allowed_hosts`) or be an IP address. A name outside the list is what a DNS-rebinding
   page sends; an IP literal cannot be rebound, so any IP is accepted (a client that reaches
   the gateway by address). `"*"` in the list turns the check off.
2. Origin (403): when a browser sends Origin, it must name an allowed host or be this very
   origin (its host and port equal to the Host header: a page the gateway served). Requests
   without Origin (curl, scripts, Prometheus) are not affected.
3. Token (401, `WWW-Authenticate: Bearer`): when a token is set, every path under /api/ and
   /metrics needs `Authorization: Bearer <token>`, compared in constant time. This runs before
   a byte of the body is read, so an unauthenticated upload of any size costs nothing; the
   routers' `require_token` dependency (gateway/api/deps.py) checks again and gives the
   OpenAPI schema its security scheme.
4. Body size (413): a Content-Length above `max_body_bytes` is refused at once, unread; a
   chunked body is read as it streams, at most `max_body_bytes` of it kept, and refused as
   soon as it grows past the limit. A refused request whose body is still coming is answered
   with `Connection: close`, so the server never reads the rest.

WebSocket handshakes get the Host and Origin checks (a refused one is closed with code 4403
before it is accepted, which the server sends as an HTTP 403); the WebSocket's own token
(`?token=`) stays with its handler in gateway/api/app.py.

`declare_errors(app)` writes into the OpenAPI schema the refusals above and the 422 of a
failed parameter check for every route that can give them (`ErrorDetail`,
`ValidationErrors` in gateway/api/models.py); route-specific answers (404, 409) are declared
on the routes with `error_response`.

What it does not do: rate limiting, TLS, CORS headers (no cross-origin use is offered).
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import socket
from collections import deque
from collections.abc import Collection
from typing import Any
from urllib.parse import urlsplit

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema
from starlette.datastructures import Headers
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from gateway.api.models import ErrorDetail, ValidationErrors

__all__ = [
    "MAX_BODY_BYTES",
    "HttpGuard",
    "allowed_host_names",
    "declare_errors",
    "error_response",
    "is_protected",
]

MAX_BODY_BYTES = 64 * 1024  # the largest request body (the only one is POST /api/v1/nodemap)
ANY_HOST = "*"
WS_REFUSED = 4403  # WebSocket close code of a refused handshake (HTTP 403 on the wire)


def allowed_host_names(bind_host: str, configured: Collection[str] | None = None) -> list[str]:
    """The host names a request may name: `configured` when given, else the default list:
    the bind address, localhost, 127.0.0.1 and ::1, and when bound beyond loopback the
    machine's host name (as itself and with .local, as mDNS announces it)."""
    if configured is not None:
        return [_normal(h) for h in configured]
    names = [bind_host, "localhost", "127.0.0.1", "::1"]
    if not _is_loopback(bind_host):
        hostname = socket.gethostname()
        names += [hostname, f"{hostname}.local"]
    return list(dict.fromkeys(_normal(h) for h in names if h))


def is_protected(path: str) -> bool:
    """Paths that need the token when one is set."""
    return path == "/metrics" or path == "/api" or path.startswith("/api/")


class HttpGuard:
    """Host, Origin, token and body-size checks before the app sees a request."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        token: str | None,
        max_body_bytes: int = MAX_BODY_BYTES,
        allowed_hosts: Collection[str] = (ANY_HOST,),
    ) -> None:
        self.app = app
        self.token = token.encode() if token is not None else None
        self.max_body_bytes = max_body_bytes
        hosts = {_normal(h) for h in allowed_hosts}
        self.any_host = ANY_HOST in hosts
        self.hosts = frozenset(hosts - {ANY_HOST})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            await self._http(scope, receive, send)
        elif scope["type"] == "websocket":
            headers = Headers(scope=scope)
            problem = self._host_problem(headers) or self._origin_problem(headers)
            if problem is not None:
                await send({"type": "websocket.close", "code": WS_REFUSED, "reason": problem})
                return
            await self.app(scope, receive, send)
        else:
            await self.app(scope, receive, send)

    async def _http(self, scope: Scope, receive: Receive, send: Send) -> None:
        headers = Headers(scope=scope)
        length_header = headers.get("content-length")
        chunked = "chunked" in headers.get("transfer-encoding", "").lower()
        pending_body = chunked or (length_header not in (None, "0"))

        async def refuse(status: int, detail: str, extra: dict[str, str] | None = None) -> None:
            await _send_error(send, status, detail, close=pending_body, headers=extra)

        if (problem := self._host_problem(headers)) is not None:
            return await refuse(400, problem)
        if (problem := self._origin_problem(headers)) is not None:
            return await refuse(403, problem)
        if self.token is not None and is_protected(scope["path"]) and not self._token_ok(headers):
            return await refuse(
                401, "missing or wrong bearer token", {"www-authenticate": "Bearer"}
            )
        limit = self.max_body_bytes
        if length_header is not None and not chunked:
            try:
                length = int(length_header)
            except ValueError:  # the HTTP parser refuses these first; kept for other servers
                return await refuse(400, f"the Content-Length {length_header!r} is not a number")
            if length > limit:
                return await refuse(
                    413,
                    f"the request body of {length} bytes is over the limit of {limit} bytes "
                    "(http.max_body_bytes)",
                )
            return await self.app(scope, receive, send)
        if not chunked:
            return await self.app(scope, receive, send)
        # Chunked: read it here, never more than the limit, then hand the app what was read.
        kept: deque[Message] = deque()
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return  # the client went away before sending all of it
            size += len(message.get("body", b""))
            if size > limit:
                return await refuse(
                    413,
                    f"the chunked request body grew past the limit of {limit} bytes "
                    "(http.max_body_bytes)",
                )
            kept.append(message)
            if not message.get("more_body", False):
                break

        async def replay() -> Message:
            return kept.popleft() if kept else await receive()

        await self.app(scope, replay, send)

    def _token_ok(self, headers: Headers) -> bool:
        assert self.token is not None
        scheme, _, value = headers.get("authorization", "").partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(value.encode(), self.token)

    def _host_problem(self, headers: Headers) -> str | None:
        if self.any_host:
            return None
        raw = headers.get("host", "")
        host = _host_of(raw)
        if host in self.hosts or _is_ip(host):
            return None
        return f"the Host header {raw!r} names a host not in http.allowed_hosts"

    def _origin_problem(self, headers: Headers) -> str | None:
        origin = headers.get("origin")
        if origin is None or self.any_host:
            return None
        try:
            parts = urlsplit(origin)
            same = parts.netloc.lower() == headers.get("host", "").lower()
            host = _normal(parts.hostname or "")
        except ValueError:
            same, host = False, ""
        if same or host in self.hosts:
            return None
        return f"the Origin {origin!r} is neither this gateway nor a host in http.allowed_hosts"


async def _send_error(
    send: Send, status: int, detail: str, *, close: bool, headers: dict[str, str] | None = None
) -> None:
    body = json.dumps({"detail": detail}).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    raw += [(k.encode(), v.encode()) for k, v in (headers or {}).items()]
    if close:  # the body is still coming: end the connection rather than read it
        raw.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


def _host_of(raw: str) -> str:
    """The host part of a Host header ('[::1]:8080' -> '::1', 'a.b:80' -> 'a.b')."""
    raw = raw.strip()
    if raw.startswith("["):
        return _normal(raw[1:].partition("]")[0])
    return _normal(raw.rpartition(":")[0] if raw.count(":") == 1 else raw)


def _normal(host: str) -> str:
    return host.strip().strip("[]").rstrip(".").lower()


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


# --- the refusals in the OpenAPI schema ----------------------------------------------------
def error_response(description: str) -> dict[str, Any]:
    """One `responses=` entry of a route: an `ErrorDetail` answer with this description."""
    return {"model": ErrorDetail, "description": description}


_EDGE = {
    "400": "the Host header names a host not in http.allowed_hosts",
    "401": "missing or wrong bearer token (only when http.token is set)",
    "403": "a browser's Origin that is neither this gateway nor an allowed host",
}
_TOO_LARGE = "a body over http.max_body_bytes (the limit is in the detail)"
_INVALID = "a parameter or the body out of range or of the wrong type"


def declare_errors(app: FastAPI) -> None:
    """Declare in the OpenAPI schema, for every API operation, the refusals of `HttpGuard`
    (400, 401, 403; 413 where it takes a body) and the 422 of a failed check of its parameters
    or body as `ValidationErrors` (FastAPI declares 422 exactly where it can happen; its own
    model is replaced), and make 422 answers that model: the location, message and type of
    each problem, not the input echoed back."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=app.routes,
        )
        _, defs = models_json_schema(
            [(ErrorDetail, "serialization"), (ValidationErrors, "serialization")],
            ref_template="#/components/schemas/{model}",
        )
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.update(defs.get("$defs", {}))
        for name in ("HTTPValidationError", "ValidationError"):
            components.pop(name, None)
        for path, operations in schema["paths"].items():
            if not is_protected(path):
                continue
            for operation in operations.values():
                responses = operation.setdefault("responses", {})
                for status, description in _EDGE.items():
                    responses.setdefault(status, _ref(ErrorDetail, description))
                if "requestBody" in operation:
                    responses.setdefault("413", _ref(ErrorDetail, _TOO_LARGE))
                if "422" in responses:
                    responses["422"] = _ref(ValidationErrors, _INVALID)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]

    @app.exception_handler(RequestValidationError)
    async def validation_errors(_request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        issues = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in exc.errors()]
        return JSONResponse({"detail": issues}, status_code=422)


def _ref(model: type[BaseModel], description: str) -> dict[str, Any]:
    return {
        "description": description,
        "content": {
            "application/json": {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}
        },
    }
