"""Helpers for the bridge tests: a small runtime of real records, and a loop in a thread.

`RecordRuntime` implements what the bridge uses of gateway.api.runtime.Runtime with records of
the exact REST/WebSocket shapes (validated with the API's own pydantic models), and fans events
out like GatewayService._publish does. `BridgeThread` runs an asyncio loop in a thread, the way
the service runs it, with the bridge as one task; `call()` runs a function on that loop.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import Callable
from typing import Any, cast

from gateway.api.models import (
    CoordinatorView,
    Health,
    Node,
    Pose,
    RegistryCounters,
    ServiceCounters,
    StageCounters,
    StoreView,
)
from gateway.config import MqttSettings
from gateway.core.clustering import ClusterStats
from gateway.core.pipeline import PipelineStats
from gateway.core.timesync import TimesyncStats
from gateway.io.process import ProcessStats
from gateway.io.serial import SerialLinkStats
from gateway.mqtt import MqttBridge
from protocol.xbee import DecoderStats


def pose_record(robot: int, index: int) -> dict[str, Any]:
    """A pose as the fusion stage emits it (the Pose model of the REST API checks it)."""
    rec: dict[str, Any] = {
        "type": "pose",
        "robot": robot,
        "t": index * 0.5,
        "index": index,
        "position": [1.0 + 0.01 * index, 2.0, 0.3],
        "views": [1, 2, 4],
        "method": "robust",
        "reproj_rms_px": 0.75,
        "tracked": [1.0 + 0.01 * index, 2.0, 0.3],
    }
    Pose.model_validate(rec)
    return rec


def node_record(node: int, reports: int) -> dict[str, Any]:
    """The Node model's documented example, renumbered (the model checks the result)."""
    extra = cast(dict[str, Any], Node.model_config["json_schema_extra"])
    example = cast(dict[str, Any], extra["example"])
    rec: dict[str, Any] = {
        **example,
        "node": node,
        "address64": f"0013A200400000{node:02X}",
        "address16": f"{0x1000 + node:04X}",
        "last_seen": 1.0 + reports,
        "messages": reports,
        "reports": reports,
        "beacons_sent": reports,
        "beacons_delivered": reports,
    }
    Node.model_validate(rec)
    return rec


def health_record() -> dict[str, Any]:
    """A health record of the REST shape: a service up for 1.5 s that has seen nothing."""
    coordinator = CoordinatorView.model_validate(
        dict.fromkeys(CoordinatorView.model_fields)
        | {"status": "asked", "answered": False, "warnings": []}
    )
    return Health(
        status="ok",
        version="test",
        uptime_s=1.5,
        process=ProcessStats(50.0, 1.0, 3),
        mqtt=None,
        coordinator=coordinator,
        serial=SerialLinkStats("loop://", True, 0, None, 0, 0),
        decoder=DecoderStats(),
        pipeline=PipelineStats(),
        fusion=None,
        method=None,
        service=ServiceCounters.model_validate(dict.fromkeys(ServiceCounters.model_fields, 0)),
        counters=StageCounters(
            pipeline=PipelineStats(),
            registry=RegistryCounters(),
            timesync=TimesyncStats(),
            clustering=ClusterStats(),
            fusion=None,
        ),
        store=StoreView.model_validate(
            dict.fromkeys(StoreView.model_fields, 0)
            | {"path": "gw.sqlite3", "run_started_utc": "2026-01-01T00:00:00+00:00"}
            | {"writing": True, "failing_for_s": None, "last_error": None, "max_size_mb": None}
        ),
        capture=None,
        sync_mode="fine",
    ).model_dump(mode="json")


class RecordRuntime:
    def __init__(self) -> None:
        self.node_records: dict[int, dict[str, Any]] = {}
        self.health_record: dict[str, Any] = health_record()
        self.nodemap_record: dict[str, Any] | None = None
        self.queues: set[asyncio.Queue[dict[str, Any]]] = set()

    def health(self) -> dict[str, Any]:
        return dict(self.health_record)

    def nodes(self) -> list[dict[str, Any]]:
        return [self.node_records[k] for k in sorted(self.node_records)]

    def nodemap(self) -> dict[str, Any] | None:
        return self.nodemap_record

    def subscribe(self) -> asyncio.Queue[dict[str, Any]]:
        q: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=1000)
        self.queues.add(q)
        return q

    def unsubscribe(self, queue: asyncio.Queue[dict[str, Any]]) -> None:
        self.queues.discard(queue)

    def publish(self, event: dict[str, Any]) -> None:
        for q in self.queues:
            q.put_nowait(event)


class BridgeThread:
    """An asyncio loop in a thread running `MqttBridge(settings).run(runtime, stop)`."""

    def __init__(self, settings: MqttSettings, runtime: Any, max_inflight: int = 20) -> None:
        self.bridge = MqttBridge(settings, max_inflight=max_inflight)
        self.runtime = runtime
        self.loop = asyncio.new_event_loop()
        self.stop = asyncio.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._main, name="bridge-loop")

    def _main(self) -> None:
        try:
            self.loop.run_until_complete(self.bridge.run(self.runtime, self.stop))
        except BaseException as exc:
            self.error = exc
        finally:
            self.loop.close()

    def __enter__(self) -> BridgeThread:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self.thread.is_alive():
            self.loop.call_soon_threadsafe(self.stop.set)
            self.thread.join(timeout=15)
        assert not self.thread.is_alive(), "the bridge did not stop"
        assert self.error is None, f"the bridge raised {self.error!r}"

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run fn(*args) on the bridge's loop (where the service publishes) and return it."""
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()

        def run() -> None:
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:
                fut.set_exception(exc)

        self.loop.call_soon_threadsafe(run)
        return fut.result(timeout=10)

    def stats(self) -> dict[str, Any]:
        return dict(self.call(self.bridge.stats))
