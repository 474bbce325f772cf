"""The API's request dependencies: the running gateway (`RuntimeDep`) and the bearer token.

Every router under /api/v1 (gateway/api/app.py, gateway/api/exports.py) takes them from
here. When the app was created with a token, `require_token` answers 401 to a request
without `Authorization: Bearer <token>`, comparing in constant time; without a token it lets
everything through. It declares the HTTP bearer scheme, so the OpenAPI schema (and /docs'
Authorize button) says how to send the token. The same check runs earlier, before any body
is read, in gateway/api/guards.py (`HttpGuard`); this one keeps a router correct on its own.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from gateway.api.runtime import Runtime

__all__ = ["RuntimeDep", "get_runtime", "require_token"]

_bearer = HTTPBearer(
    auto_error=False,
    description="`Authorization: Bearer <http.token>`, required when the gateway has a token",
)


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    return runtime


def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    token: str | None = request.app.state.token
    if token is None:
        return
    value = credentials.credentials if credentials is not None else ""
    if credentials is None or not hmac.compare_digest(value.encode(), token.encode()):
        raise HTTPException(401, "missing or wrong bearer token", {"WWW-Authenticate": "Bearer"})


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
