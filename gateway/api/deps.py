"""The API's request dependencies: the running gateway (`RuntimeDep`) and the bearer token.

Every router under /api/v1 (gateway/api/app.py, gateway/api/exports.py) takes them from
here. When the app was created with a token, `require_token` answers 401 to a request
without `Authorization: Bearer <token>`, comparing in constant time; without a token it lets
everything through. It declares the HTTP bearer scheme, so the OpenAPI schema (and /docs'
Authorize button) says how to send the token. The same check runs earlier, before any body
is read, in gateway/api/guards.py (`HttpGuard`); this one keeps a router correct on its own.

`read_store(call)` runs a read of the store's history (SQLite) on one of HISTORY_READERS
threads of the API's own, for every router that reads it. Each thread that reads the store
keeps a connection of its own, with its page cache (gateway/io/store.py; about 2 MB each), for
as long as it lives. anyio's shared pool, where these reads ran before (behind a limiter of
the same size), makes a new thread whenever no idle one is at hand as a call comes in and drops
idle ones only at a later call: under 50 clients polling a history page it had 15 threads that
had read, 15 connections and about 30 MB of page caches (glibc's malloc_stats of the running
gateway), all still there after the load (bench/bench_api.py, part 4). Here the readers are
HISTORY_READERS threads for the life of the process, so the store never has more read
connections than that, and more requests wait for one (on the event loop: no thread each).
"""

from __future__ import annotations

import asyncio
import hmac
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Annotated, TypeVar

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from gateway.api.runtime import Runtime

__all__ = ["HISTORY_READERS", "RuntimeDep", "get_runtime", "read_store", "require_token"]

HISTORY_READERS = 4  # threads reading the store's history at once

# Not the default pool of 40 threads: at most HISTORY_READERS take the interpreter lock from
# the event loop, which also runs the pipeline and the WebSocket, and hold a store connection.
_READERS = ThreadPoolExecutor(HISTORY_READERS, thread_name_prefix="history-reader")

T = TypeVar("T")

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


async def read_store(call: Callable[[], T]) -> T:
    """`call()` (a read of the store) on one of the HISTORY_READERS threads; its result."""
    return await asyncio.get_running_loop().run_in_executor(_READERS, call)
