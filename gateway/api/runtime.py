"""What the API needs from the running gateway, as a protocol the service implements.

Tests and other front ends can provide their own `Runtime` (a real one over a replayed
capture, for instance); the routers only depend on this interface. Views are the typed
records of gateway/api/models.py, each a snapshot a router can serialise on any thread.
"""

from __future__ import annotations

import asyncio
from typing import Any, Protocol

from gateway.api.models import (
    CamerasDocument,
    Health,
    Measurements,
    Node,
    NodeMap,
    NodeMapStatus,
    PosePrediction,
)
from gateway.io.store import Store


class Runtime(Protocol):
    store: Store

    def health(self) -> Health:
        """Uptime, serial link state, decoder and pipeline counters."""
        ...

    def nodes(self) -> list[Node]:
        """Every node the gateway knows, with link and clock statistics."""
        ...

    def nodemap(self) -> NodeMap | None:
        """The latest node map (NODEMAP.json form), or None."""
        ...

    def measurements(self) -> Measurements:
        """MEAS.json of the ranging and vision rounds received (docs/nodemap.md)."""
        ...

    def recompute_nodemap(self, method: str) -> NodeMap:
        """Recompute the node map from the kept measurements (ValueError: too few)."""
        ...

    def nodemap_status(self) -> NodeMapStatus:
        """What the node map is computed from and when (docs/nodemap.md)."""
        ...

    def predict(self, robot: int) -> PosePrediction | None:
        """`robot`'s tracked state predicted to now, or None (no track, or no fusion)."""
        ...

    def cameras(self) -> CamerasDocument | None:
        """The calibrated cameras in use (CAMERAS.json form), or None."""
        ...

    def subscribe(self) -> asyncio.Queue[dict[str, Any]]:
        """A queue that receives every live event (poses, groups, node updates)."""
        ...

    def unsubscribe(self, queue: asyncio.Queue[dict[str, Any]]) -> None: ...
