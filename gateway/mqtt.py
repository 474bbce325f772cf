"""The MQTT bridge: the gateway's live events on an MQTT broker (docs/mqtt.md).

`MqttBridge.run(runtime, stop)` runs beside the HTTP server on the service's asyncio loop.
It takes every event from `runtime.subscribe()` (the same dicts the WebSocket sends) and
publishes them, encoded as the WebSocket encodes them (non-finite numbers as null, as REST
sends them; `encode_event`):

    <prefix>/status               "online" on connect, "offline" on a clean stop; the same
                                  "offline" is the last will the broker sends if we die
    <prefix>/robots/<sig>/pose    every pose: provisional ones (unless `provisional = false`)
                                  and each closed group's
    <prefix>/robots/<sig>/group   every closed view group (only with `groups = true`)
    <prefix>/nodes/<id>           the REST record of a node (GET /api/v1/nodes/<id>), retained
    <prefix>/health               the REST health record (GET /api/v1/health), retained
    <prefix>/nodemap              the REST node map (GET /api/v1/nodemap), retained
    <prefix>/events/<type>        any other event type, as sent on the WebSocket

Guarantees. The loop never waits on the network: paho-mqtt's network thread does the
connecting, reading and writing, and reconnects with exponential backoff (reconnect_min_s
doubling up to reconnect_max_s) whenever the broker goes away; its callbacks are handed back
to the loop with call_soon_threadsafe. At most `max_inflight` publications are unacknowledged
at a time (for QoS 0: written to the socket); beyond that, and while the broker is away,
events wait in a queue of `queue_size` where the oldest is dropped and counted when it is full.
Retained records (status, health, nodes, node map) wait apart from the stream of poses, one
per topic (the newest replaces an older one not yet sent), so a flood of poses never pushes
out a node's state. On every (re)connect the bridge publishes "online" and then a fresh
snapshot of health, every node and the node map, so a broker that restarted without
persistence gets its retained records back. Bad events are counted and logged, never raised.

What it does not do: TLS, and delivery of the few publications in flight at QoS 0 when the
connection drops (QoS 1 and 2 publications in flight are resent by paho-mqtt on reconnect).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode

from gateway.config import MqttSettings
from gateway.io.json_records import encode_event

log = logging.getLogger("wmsn.mqtt")

ONLINE = b"online"
OFFLINE = b"offline"
_TOPIC_LEVEL = re.compile(r"[A-Za-z0-9_\-]{1,64}")


class BridgeRuntime(Protocol):
    """The part of gateway.api.runtime.Runtime the bridge uses (GatewayService has it all)."""

    def health(self) -> dict[str, Any]: ...

    def nodes(self) -> list[dict[str, Any]]: ...

    def nodemap(self) -> dict[str, Any] | None: ...

    def subscribe(self) -> asyncio.Queue[dict[str, Any]]: ...

    def unsubscribe(self, queue: asyncio.Queue[dict[str, Any]]) -> None: ...


class MqttBridge:
    """Publishes a runtime's events to an MQTT broker; see the module docstring."""

    def __init__(self, settings: MqttSettings, *, max_inflight: int = 20) -> None:
        self.settings = settings
        self.max_inflight = max_inflight
        p = settings.topic_prefix
        self.status_topic = f"{p}/status"
        self.health_topic = f"{p}/health"
        self.nodemap_topic = f"{p}/nodemap"
        self.connected = False
        self.counters = {
            "connects": 0,
            "disconnects": 0,
            "connect_failures": 0,
            "published": 0,
            "dropped_oldest": 0,
            "publish_errors": 0,
            "bad_events": 0,
            "bridge_errors": 0,
        }
        self.last_error: str | None = None
        self._stream: deque[tuple[str, bytes]] = deque()
        self._state: dict[str, bytes] = {}
        self._status_pending = False
        self._refresh_now = True
        self._closing = False
        self._inflight: set[int] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake = asyncio.Event()

    # --- topics ---------------------------------------------------------------------------
    def pose_topic(self, robot: int) -> str:
        return f"{self.settings.topic_prefix}/robots/{robot}/pose"

    def group_topic(self, robot: int) -> str:
        return f"{self.settings.topic_prefix}/robots/{robot}/group"

    def node_topic(self, node: int) -> str:
        return f"{self.settings.topic_prefix}/nodes/{node}"

    def stats(self) -> dict[str, Any]:
        """Counters for the health record: link state, what was sent, what was dropped."""
        return {
            "broker": f"{self.settings.host}:{self.settings.port}",
            "connected": self.connected,
            **self.counters,
            "queued": len(self._stream),
            "state_pending": len(self._state) + self._status_pending,
            "inflight": len(self._inflight),
            "last_error": self.last_error,
        }

    # --- lifecycle ------------------------------------------------------------------------
    async def run(self, runtime: BridgeRuntime, stop: asyncio.Event) -> None:
        """Publish until `stop` is set, then say "offline" and disconnect. Never raises
        for a broker problem: those are logged, counted and retried."""
        loop = self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        s = self.settings
        try:
            client = self._make_client()
            client.connect_async(s.host, s.port, keepalive=s.keepalive_s)
            client.loop_start()
        except Exception as exc:  # a setting paho refuses: say so, and keep out of the way
            self.last_error = f"cannot start the MQTT client for {s.host}:{s.port}: {exc}"
            log.error("MQTT bridge not started: %s", self.last_error)
            await stop.wait()
            return
        log.info("MQTT bridge to %s:%d, prefix %s", s.host, s.port, s.topic_prefix)
        queue = runtime.subscribe()
        pump = asyncio.create_task(self._pump(runtime, queue))
        stopper = asyncio.create_task(stop.wait())
        stopper.add_done_callback(lambda _: self._wake.set())
        try:
            next_state = loop.time()
            while not stop.is_set():
                try:
                    if self._refresh_now or loop.time() >= next_state:
                        self._refresh_now = False
                        self._snapshot(runtime)
                        next_state = loop.time() + s.state_interval_s
                    if self.connected:
                        self._flush(client)
                except Exception:  # a bug here must not take the service down with it
                    self.counters["bridge_errors"] += 1
                    log.exception("MQTT bridge error; going on")
                self._wake.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), max(0.0, next_state - loop.time()))
        finally:
            pump.cancel()
            stopper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pump
            runtime.unsubscribe(queue)
            try:
                await self._close(client)
            except Exception:  # stopping must not fail the service's shutdown
                log.exception("MQTT bridge: error while disconnecting")

    def _make_client(self) -> mqtt.Client:
        s = self.settings
        client = mqtt.Client(
            CallbackAPIVersion.VERSION2,
            client_id=s.client_id or "",
            protocol=mqtt.MQTTv311,
            clean_session=True,
        )
        if s.username is not None:
            password = s.password.get_secret_value() if s.password is not None else None
            client.username_pw_set(s.username, password)
        client.will_set(self.status_topic, OFFLINE, qos=s.qos, retain=True)
        client.reconnect_delay_set(s.reconnect_min_s, s.reconnect_max_s)  # type: ignore[arg-type]
        client.on_connect = self._paho_on_connect
        client.on_disconnect = self._paho_on_disconnect
        client.on_connect_fail = self._paho_on_connect_fail
        client.on_publish = self._paho_on_publish
        return client

    async def _close(self, client: mqtt.Client) -> None:
        self._closing = True
        if self.connected:
            info = client.publish(self.status_topic, OFFLINE, qos=self.settings.qos, retain=True)
            if info.rc == MQTTErrorCode.MQTT_ERR_SUCCESS:
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(info.wait_for_publish, 2.0)
        client.disconnect()
        await asyncio.to_thread(client.loop_stop)
        self.connected = False

    # --- events in ------------------------------------------------------------------------
    async def _pump(self, runtime: BridgeRuntime, queue: asyncio.Queue[dict[str, Any]]) -> None:
        """Empty the runtime's queue as fast as it fills, so the service never drops for us."""
        while True:
            event = await queue.get()
            self._accept(runtime, event)
            while True:
                try:
                    event = queue.get_nowait()
                except asyncio.QueueEmpty:
                    break
                self._accept(runtime, event)
            self._wake.set()

    def _accept(self, runtime: BridgeRuntime, event: Any) -> None:
        try:
            kind = event.get("type") if isinstance(event, dict) else None
            if kind == "pose":
                if event.get("provisional") is True and not self.settings.provisional:
                    return
                self._enqueue(self.pose_topic(_int_field(event, "robot")), encode_event(event))
            elif kind == "group":
                if self.settings.groups:
                    topic = self.group_topic(_int_field(event, "robot"))
                    self._enqueue(topic, encode_event(event))
            elif kind == "node":
                node = _int_field(event, "node")
                for rec in runtime.nodes():
                    if rec.get("node") == node:
                        self._state[self.node_topic(node)] = encode_event(rec)
            elif kind == "nodemap":
                nm = runtime.nodemap()
                if nm is None:
                    nm = {k: v for k, v in event.items() if k != "type"}
                self._state[self.nodemap_topic] = encode_event(nm)
            elif isinstance(kind, str) and _TOPIC_LEVEL.fullmatch(kind):
                self._enqueue(f"{self.settings.topic_prefix}/events/{kind}", encode_event(event))
            else:
                raise ValueError(f"event without a usable 'type' (got {kind!r})")
        except Exception as exc:  # one bad event (or runtime bug) must not stop the pump
            self.counters["bad_events"] += 1
            log.warning("MQTT bridge: skipped an event: %s", exc)

    def _enqueue(self, topic: str, payload: bytes) -> None:
        if len(self._stream) >= self.settings.queue_size:
            self._stream.popleft()
            self.counters["dropped_oldest"] += 1
        self._stream.append((topic, payload))

    def _snapshot(self, runtime: BridgeRuntime) -> None:
        """Current health, every node and the node map, as retained records to send."""
        try:
            self._state[self.health_topic] = encode_event(runtime.health())
            for rec in runtime.nodes():
                self._state[self.node_topic(_int_field(rec, "node"))] = encode_event(rec)
            nm = runtime.nodemap()
            if nm is not None:
                self._state[self.nodemap_topic] = encode_event(nm)
        except Exception as exc:  # a runtime bug must not stop the bridge
            self.counters["bad_events"] += 1
            log.exception("MQTT bridge: cannot read the runtime state: %s", exc)

    # --- events out -----------------------------------------------------------------------
    def _flush(self, client: mqtt.Client) -> None:
        """Publish waiting records while fewer than max_inflight are unacknowledged:
        status first, then retained state, then the stream, oldest first."""
        retain = self.settings.retain
        undo: Callable[[tuple[str, bytes]], None]
        while len(self._inflight) < self.max_inflight:
            if self._status_pending:
                self._status_pending = False
                item, keep, undo = (self.status_topic, ONLINE), True, self._undo_status
            elif self._state:
                topic = next(iter(self._state))
                item, keep, undo = (topic, self._state.pop(topic)), retain, self._undo_state
            elif self._stream:
                item, keep, undo = self._stream.popleft(), False, self._stream.appendleft
            else:
                return
            try:
                info = client.publish(item[0], item[1], qos=self.settings.qos, retain=keep)
            except (ValueError, TypeError) as exc:
                self.counters["publish_errors"] += 1
                self.last_error = f"publish to {item[0]}: {exc}"
                continue
            if info.rc == MQTTErrorCode.MQTT_ERR_SUCCESS:
                self._inflight.add(info.mid)
            elif info.rc == MQTTErrorCode.MQTT_ERR_NO_CONN:
                # The connection just dropped (its callback is on the way). paho-mqtt keeps a
                # QoS 1/2 publication and sends it after reconnecting; a QoS 0 one we keep.
                if self.settings.qos == 0:
                    undo(item)
                else:
                    self._inflight.add(info.mid)
                return
            else:
                self.counters["publish_errors"] += 1
                self.last_error = f"publish to {item[0]}: {mqtt.error_string(info.rc)}"

    def _undo_status(self, item: tuple[str, bytes]) -> None:
        self._status_pending = True

    def _undo_state(self, item: tuple[str, bytes]) -> None:
        self._state.setdefault(item[0], item[1])

    # --- paho-mqtt callbacks: network thread -> loop --------------------------------------
    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is closed: nothing to tell
                loop.call_soon_threadsafe(fn, *args)

    def _paho_on_connect(
        self, client: Any, userdata: Any, flags: Any, reason_code: Any, properties: Any = None
    ) -> None:
        self._call(self._on_connect, bool(reason_code.is_failure), str(reason_code))

    def _paho_on_disconnect(
        self, client: Any, userdata: Any, flags: Any, reason_code: Any, properties: Any = None
    ) -> None:
        self._call(self._on_disconnect, str(reason_code))

    def _paho_on_connect_fail(self, client: Any, userdata: Any) -> None:
        self._call(self._on_connect_fail)

    def _paho_on_publish(
        self, client: Any, userdata: Any, mid: int, reason_code: Any, properties: Any
    ) -> None:
        self._call(self._on_publish, mid)

    def _on_connect(self, failed: bool, reason: str) -> None:
        if failed:
            self.counters["connect_failures"] += 1
            self.last_error = f"broker refused the connection: {reason}"
            log.warning("MQTT broker %s refused us: %s", self.stats()["broker"], reason)
            return
        self.connected = True
        self.counters["connects"] += 1
        self._forget_lost_inflight()
        self._status_pending = True
        self._refresh_now = True
        log.info("MQTT connected to %s", self.stats()["broker"])
        self._wake.set()

    def _on_disconnect(self, reason: str) -> None:
        if self.connected and not self._closing:
            self.counters["disconnects"] += 1
            self.last_error = f"disconnected: {reason}"
            log.warning("MQTT broker %s went away: %s", self.stats()["broker"], reason)
        self.connected = False
        self._forget_lost_inflight()

    def _forget_lost_inflight(self) -> None:
        """QoS 0 publications in flight die with the connection; paho-mqtt sends QoS 1/2
        ones again after reconnecting, and their acknowledgements still come."""
        if self.settings.qos == 0:
            self._inflight.clear()

    def _on_connect_fail(self) -> None:
        self.counters["connect_failures"] += 1
        self.last_error = "cannot connect to the broker"

    def _on_publish(self, mid: int) -> None:
        if mid in self._inflight:
            self._inflight.discard(mid)
            self.counters["published"] += 1
            self._wake.set()


def _int_field(record: dict[str, Any], name: str) -> int:
    value = record.get(name)
    if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(f"{record.get('type', 'record')} field {name!r} is {value!r}, not an int")
    return value
