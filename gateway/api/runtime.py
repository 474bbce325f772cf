"""What the API needs from the running gateway, as a protocol the service implements.

Tests and other front ends can provide their own `Runtime` (a real one over a replayed
capture, for instance); the routers only depend on this interface.
"""

from __future__ import annotations

import asyncio
from typing import Any, Protocol

from gateway.io.store import Store


class Runtime(Protocol):
    store: Store

    def health(self) -> dict[str, Any]:
        """Uptime, serial link state, decoder and pipeline counters."""
        ...

    def nodes(self) -> list[dict[str, Any]]:
        """Every node the gateway knows, with link and clock statistics."""
        ...

    def nodemap(self) -> dict[str, Any] | None:
        """The latest node map (NODEMAP.json form), or None."""
        ...

    def recompute_nodemap(self, method: str) -> dict[str, Any]:
        """Recompute the node map from the kept measurements."""
        ...

    def cameras(self) -> dict[str, Any] | None:
        """The calibrated cameras in use (CAMERAS.json form), or None."""
        ...

    def subscribe(self) -> asyncio.Queue[dict[str, Any]]:
        """A queue that receives every live event (poses, groups, node updates)."""
        ...

    def unsubscribe(self, queue: asyncio.Queue[dict[str, Any]]) -> None: ...
