"""The live gateway: lifecycle and wiring of serial link, pipeline, store, API and MQTT.

One asyncio loop owns the pipeline and everything it keeps. The serial link's reader thread
(gateway/io/serial.py) hands each chunk, stamped with its receive time, to the loop; the
loop appends it to the capture (when recording), decodes frames, feeds the pipeline, writes
the frames the pipeline asks for, and hands each event to the handler its type is registered
with (`_handlers`, one entry per event type of gateway/core/events.py): store, WebSocket
subscribers, log. A timer ticks the pipeline every 100 ms (watermarks, beacons), and once
more when a group is due (`Pipeline.next_timer`: a missing report given up). The HTTP
server (uvicorn) and the MQTT bridge run on the same loop.

The API's views (`health()`, `nodes()`, the node map) are typed records (gateway/api/
models.py) built on the loop from the state it owns, whichever thread asks: a reader never
walks the registry or the clock models while the loop changes them.

The node map is recomputed by itself when the nodes' measurements justify it (the rule of
gateway/calibration/nodemap/live.py, checked at most once a second) and on request; either
way the computation runs on one worker thread, never on the loop, from a MEAS.json snapshot
taken on the loop, and its result is kept, stored and published on the loop.

Gateway time is seconds since the service started (time.monotonic), so it never jumps.
Under systemd (Type=notify, gateway/io/systemd.py) the service reports READY=1 once the port
and the HTTP server are up, and pings WATCHDOG=1 while the reader thread is alive and the data
path makes progress (gateway/io/liveness.py: the loop ticks and the chunks read get through
the pipeline); health says "degraded", with a reason, when the port is closed or has given no
frame for 3 sync periods.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import copy
import datetime
import ipaddress
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, TypeVar

from gateway import __version__
from gateway.api.models import (
    CamerasDocument,
    CaptureView,
    CoordinatorView,
    Health,
    MeasuredCounts,
    Measurements,
    MqttView,
    Node,
    NodeMap,
    NodeMapStatus,
    PosePrediction,
    ServiceCounters,
    StageCounters,
    StoreView,
)
from gateway.calibration.camera_files import load_cameras
from gateway.calibration.nodemap import DEFAULT_METHOD as DEFAULT_NODEMAP_METHOD
from gateway.calibration.nodemap import calibrate_nodes
from gateway.calibration.nodemap.live import MeasuredSet, RecomputeRule
from gateway.calibration.nodemap.received import measurements_from_nodes
from gateway.config import Settings
from gateway.core.events import (
    BeaconSent,
    CameraChanged,
    CoordinatorChecked,
    Event,
    GroupClosed,
    MeasurementReceived,
    NodeJoined,
    PayloadRejected,
    PoseEstimated,
    SendFrame,
    StatusReceived,
)
from gateway.core.pipeline import Pipeline, group_record
from gateway.io.capture import CaptureWriter
from gateway.io.doctor import RunMonitor
from gateway.io.json_records import EncodedRecord
from gateway.io.liveness import SILENCE_PERIODS, Liveness
from gateway.io.process import process_stats
from gateway.io.replay import LIVE_TICK_S
from gateway.io.serial import SerialLink, SerialLinkStats
from gateway.io.store import Store
from gateway.io.systemd import sd_notify
from gateway.mqtt import MqttBridge
from gateway.pipeline_config import from_settings
from protocol import layout as L
from protocol.xbee import FrameDecoder, encode_frame

log = logging.getLogger("wmsn.service")

TICK_S = LIVE_TICK_S  # replay imitates this timer (gateway/io/replay.py)
FLUSH_S = 0.5
NODEMAP_CHECK_S = 1.0  # how often the node-map rule is evaluated while measurements arrive
T = TypeVar("T")
E = TypeVar("E")

CAMERA_NAMES = {L.PIXY_NONE: "none", L.PIXY_CMUCAM5: "Pixy (CMUcam5)", L.PIXY_PIXY2: "Pixy2"}


class GatewayService:
    """The running gateway; implements gateway.api.runtime.Runtime."""

    def __init__(
        self,
        settings: Settings,
        port: str | None = None,
        port_check: Callable[[], str | None] | None = None,
    ) -> None:
        self.settings = settings
        self.port_check = port_check  # asked before every reopen of the port (io/serial.py)
        chosen = port or settings.serial.port
        if chosen is None:
            raise ValueError("no serial port: pass one or set serial.port")
        self.port = chosen
        # Gateway time is kept in integer nanoseconds since start: the pipeline gets ns / 1e9
        # and a capture records the same ns, so `replay` hands the pipeline the very same
        # floats the live service did.
        self.t0_ns = time.monotonic_ns()
        self.t0 = self.t0_ns / 1e9
        self.store = Store(settings.database, retention=settings.retention)
        self._cameras: CamerasDocument | None = None
        models = None
        if settings.cameras is not None:
            # CameraFileError (a ValueError naming the file and field) when missing or invalid
            models = load_cameras(settings.cameras)
            self._cameras = CamerasDocument.model_validate(
                json.loads(Path(settings.cameras).read_text())
            )
        self.pipeline = Pipeline(from_settings(settings, models))
        self.decoder = FrameDecoder(api_mode=settings.serial.api_mode)
        self.capture: CaptureWriter | None = None
        self._subscribers: set[asyncio.Queue[dict[str, Any]]] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        stored = self.store.document("nodemap")
        self._nodemap: NodeMap | None = NodeMap.model_validate(stored) if stored else None
        self._nodemap_live = _LiveNodeMap()
        self.counters = {name: 0 for name in ServiceCounters.model_fields}
        self.link: SerialLink | None = None
        self.monitor = RunMonitor(self.port, settings.serial.baud, settings.serial.api_mode)
        self.liveness = Liveness(SILENCE_PERIODS * settings.sync.period_s)  # io/liveness.py
        self._queried_reconnects = 0
        self.mqtt: MqttBridge | None = MqttBridge(settings.mqtt) if settings.mqtt.enabled else None
        self._handlers: dict[type[Any], Callable[[Any], None]] = {}
        self._due_tick: asyncio.TimerHandle | None = None  # _arm_due_tick
        self._due_tick_at: float | None = None
        self._stopping = False
        self._on(SendFrame, self._send_frame)
        self._on(GroupClosed, self._group_closed)
        self._on(PoseEstimated, self._pose_estimated)
        self._on(NodeJoined, lambda ev: self._node_changed(ev.node_id, ev.time))
        self._on(StatusReceived, lambda ev: self._node_changed(ev.status.node_id, ev.time))
        self._on(CameraChanged, self._camera_changed)
        self._on(CoordinatorChecked, self._coordinator_checked)
        self._on(PayloadRejected, self._payload_rejected)
        self._on(MeasurementReceived, self._measurement_received)  # the registry keeps it
        self._on(BeaconSent, _ignore)  # timesync keeps it; nothing to fan out

    def now_ns(self) -> int:
        return time.monotonic_ns() - self.t0_ns

    def now(self) -> float:
        return self.now_ns() / 1e9

    # --- Runtime interface: views built on the loop --------------------------------------
    def health(self) -> Health:
        return self._on_loop(self._health)

    def _health(self) -> Health:
        link = self.link
        serial = link.stats() if link is not None else None
        fusion = self.pipeline.fusion
        connected = serial is not None and serial.connected
        reason = self.liveness.silence(self.now(), connected)
        return Health(
            status="ok" if reason is None else "degraded",
            reason=reason,
            version=__version__,
            uptime_s=round(self.now(), 3),
            process=process_stats(),
            mqtt=MqttView.model_validate(self.mqtt.stats()) if self.mqtt is not None else None,
            coordinator=CoordinatorView.model_validate(self.pipeline.coordinator.state()),
            serial=serial or SerialLinkStats(self.port, False, 0, None, 0, 0),
            decoder=copy.copy(self.decoder.stats),
            pipeline=copy.copy(self.pipeline.stats),
            fusion=copy.copy(fusion.stats) if fusion is not None else None,
            method=self.settings.method if fusion is not None else None,
            service=ServiceCounters(
                **{**self.counters, "websocket_clients": len(self._subscribers)}
            ),
            counters=StageCounters.model_validate(self.pipeline.counters()),
            store=StoreView.model_validate(self.store.stats()),
            capture=CaptureView.model_validate(self.capture.stats()) if self.capture else None,
            sync_mode=self.settings.sync.mode,
            nodemap=self._nodemap_status(),
        )

    def nodes(self) -> list[Node]:
        return self._on_loop(self._nodes)

    def _nodes(self) -> list[Node]:
        now = self.now()
        timesync = self.pipeline.timesync
        return [
            Node.of(rec, timesync.clock_state(node_id, now), now)
            for node_id, rec in sorted(self.pipeline.registry.nodes.items())
        ]

    def nodemap(self) -> NodeMap | None:
        return self._nodemap

    def measurements(self) -> Measurements:
        meas = self._on_loop(lambda: measurements_from_nodes(self.pipeline.registry.nodes))
        meas.pop("compass", None)  # not in the API's model (the firmware sends none)
        return Measurements.model_validate(meas)

    def nodemap_status(self) -> NodeMapStatus:
        return self._on_loop(self._nodemap_status)

    def recompute_nodemap(self, method: str) -> NodeMap:
        """Compute the node map now (on the worker thread, after one that is running) and
        wait for it; ValueError when the measurements are too few or calibration refuses."""

        def start() -> concurrent.futures.Future[NodeMap]:
            meas = measurements_from_nodes(self.pipeline.registry.nodes)
            measured = MeasuredSet.of(meas)
            if not self._nodemap_live.rule.mappable(measured):
                raise ValueError(
                    "not enough ranging measurements for a node map: ranges from "
                    f"{measured.ranged_nodes} nodes received, at least 3 needed"
                )
            self._nodemap_live.method = method  # the rule recomputes with the method asked
            return self._start_nodemap(meas, measured, method, "request")

        return self._on_loop(start).result(timeout=300)

    # --- the live node map: rule on the loop, computation on the worker thread ----------
    def _measurement_received(self, _ev: MeasurementReceived) -> None:
        self._nodemap_live.dirty = True

    def _maybe_recompute_nodemap(self) -> None:
        """On the loop, every tick: start a computation when the rule says so (cheap checks
        first: the MEAS.json snapshot is taken at most once per NODEMAP_CHECK_S)."""
        live, now = self._nodemap_live, self.now()
        if not self.settings.nodemap.auto:
            return
        if not live.dirty or live.running or now < live.next_check:
            return
        if live.last_ended is not None and now - live.last_ended < live.rule.min_interval_s:
            return
        live.next_check = now + NODEMAP_CHECK_S
        live.dirty = False
        meas = measurements_from_nodes(self.pipeline.registry.nodes)
        measured = MeasuredSet.of(meas)
        if live.rule.due(measured, live.computed_from, now, live.last_ended, live.running > 0):
            self._start_nodemap(meas, measured, live.method, "auto")

    def _start_nodemap(
        self,
        meas: dict[str, Any],
        measured: MeasuredSet,
        method: str,
        trigger: Literal["auto", "request"],
    ) -> concurrent.futures.Future[NodeMap]:
        """On the loop: run calibrate_nodes(meas) on the worker thread; the returned future
        is done once the result is kept (or has failed)."""
        live = self._nodemap_live
        live.running += 1
        done: concurrent.futures.Future[NodeMap] = concurrent.futures.Future()
        t_start = self.now()

        def compute() -> NodeMap:
            return NodeMap.model_validate(calibrate_nodes(meas, method=method).to_json())

        def finished(work: concurrent.futures.Future[NodeMap]) -> None:  # worker thread
            self._call_soon(self._nodemap_finished, work, done, measured, method, trigger, t_start)

        live.pool.submit(compute).add_done_callback(finished)
        return done

    def _nodemap_finished(
        self,
        work: concurrent.futures.Future[NodeMap],
        done: concurrent.futures.Future[NodeMap],
        measured: MeasuredSet,
        method: str,
        trigger: Literal["auto", "request"],
        t_start: float,
    ) -> None:
        """On the loop: keep, store and publish a computed map, or note why there is none."""
        live = self._nodemap_live
        now = self.now()
        live.running -= 1
        live.last_ended = now
        live.computed_from = measured  # the rule compares with what was last tried
        exc = work.exception()
        if exc is not None:
            live.failures += 1
            live.last_error = str(exc) or type(exc).__name__
            if not isinstance(exc, ValueError):
                log.error("node map computation failed", exc_info=exc)
            done.set_exception(exc)
            return
        result = work.result()
        live.computations += 1
        live.last_error = None
        live.served = _ServedMap(
            trigger,
            method,
            t_start,
            datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            now - t_start,
            _counts(measured),
        )
        document = result.model_dump(mode="json")
        self._nodemap = result
        try:
            self.store.put_document("nodemap", document, now)
            self.store.flush()
        finally:
            self._publish({"type": "nodemap", **document})
            done.set_result(result)

    def _nodemap_status(self) -> NodeMapStatus:
        live = self._nodemap_live
        served = live.served
        rule = live.rule
        auto = (
            f"recomputed by itself when ranges from at least {rule.min_nodes} nodes are "
            f"held and a ranged node is missing from the last map or at least "
            f"{rule.min_change:.0%} of the measurements changed since it, at most once per "
            f"{rule.min_interval_s:g} s, one at a time"
        )
        return NodeMapStatus(
            received=_counts(MeasuredSet.of(measurements_from_nodes(self.pipeline.registry.nodes))),
            auto=self.settings.nodemap.auto,
            rule=auto
            if self.settings.nodemap.auto
            else "computed only on request (nodemap.auto = false)",
            computing=live.running > 0,
            computations=live.computations,
            failures=live.failures,
            trigger=served.trigger if served else ("stored" if self._nodemap else None),
            method=self._nodemap.method if self._nodemap is not None else None,
            computed_at_s=round(served.at_s, 3) if served else None,
            computed_utc=served.utc if served else None,
            duration_s=round(served.duration_s, 3) if served else None,
            computed_from=served.counts if served else None,
            last_error=live.last_error,
        )

    def _call_soon(self, fn: Callable[..., None], *args: Any) -> None:
        """Run fn(*args) on the loop from another thread (at once when there is no loop)."""
        loop = self._loop
        if loop is None or not loop.is_running():
            fn(*args)
            return
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: nothing to keep
            loop.call_soon_threadsafe(fn, *args)

    def _on_loop(self, fn: Callable[[], T]) -> T:
        """Run `fn` on the service's loop thread (at once when already there, or when the
        loop is not running) and return its result: the pipeline's state and the subscriber
        queues belong to that thread."""
        loop = self._loop
        if loop is None or not loop.is_running() or _running_loop() is loop:
            return fn()

        async def call() -> T:
            return fn()

        return asyncio.run_coroutine_threadsafe(call(), loop).result(timeout=30)

    def predict(self, robot: int) -> PosePrediction | None:
        """The now-cast: `robot`'s tracker predicted to the current gateway time, on the loop
        (the trackers belong to it); None without fusion or a track of that robot."""

        def on_loop() -> PosePrediction | None:
            fusion = self.pipeline.fusion
            p = fusion.predict(robot, self.now()) if fusion is not None else None
            if p is None:
                return None
            return PosePrediction(
                robot=p.robot,
                t=p.t,
                position=list(p.position),
                velocity=list(p.velocity),
                covariance=[list(row) for row in p.covariance],
                t_measured=p.t_measured,
                age_s=p.t - p.t_measured,
                run=self.store.run,
            )

        return self._on_loop(on_loop)

    def cameras(self) -> CamerasDocument | None:
        return self._cameras

    def subscribe(self) -> asyncio.Queue[dict[str, Any]]:
        q: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=1000)
        self._subscribers.add(q)
        return q

    def unsubscribe(self, queue: asyncio.Queue[dict[str, Any]]) -> None:
        self._subscribers.discard(queue)

    # --- data path --------------------------------------------------------------------
    def _publish(self, event: dict[str, Any]) -> None:
        for q in self._subscribers:
            try:
                q.put_nowait(event)
            except asyncio.QueueFull:
                self.counters["events_dropped_slow_clients"] += 1

    def on_chunk(self, rx_ns: int, data: bytes) -> None:
        """Reader thread -> loop."""
        loop = self._loop
        if loop is not None:
            self.liveness.handed()
            loop.call_soon_threadsafe(self._process_chunk, rx_ns, data)

    def _process_chunk(self, rx_ns: int, data: bytes) -> None:
        self.counters["chunks"] += 1
        if self.capture is not None:
            self.capture.write("rx", data, mono_ns=rx_ns)
        rx_time = rx_ns / 1e9
        frames = self.decoder.feed(data)
        for frame in frames:
            self.monitor.frame(rx_time, frame)
            self._handle(self.pipeline.feed_received(rx_time, frame))
        self.liveness.processed(rx_time, len(frames))
        self._arm_due_tick()

    def _arm_due_tick(self) -> None:
        """Tick once more when the pipeline's next group is due (Pipeline.next_timer), besides
        the TICK_S period: a missing report is given up when due, not up to TICK_S later.
        Such ticks are recorded like the others, so a replay of the capture ticks there too."""
        loop, due = self._loop, self.pipeline.next_timer()
        if loop is None or self._stopping or due is None or due == self._due_tick_at:
            return
        if self._due_tick is not None:
            self._due_tick.cancel()
        self._due_tick_at = due
        self._due_tick = loop.call_at(self.t0 + due, self._due_tick_fired)

    def _due_tick_fired(self) -> None:
        self._due_tick = self._due_tick_at = None
        self._tick()

    def _tick(self) -> None:
        link = self.link
        if link is not None and link.connected and link.reconnects != self._queried_reconnects:
            self._queried_reconnects = link.reconnects  # the port is back: ask again
            self._handle(self.pipeline.start(self.now()))
        t_ns = self.now_ns()
        self.liveness.ticked(t_ns / 1e9)
        if self.capture is not None:
            self.capture.write("tick", b"", mono_ns=t_ns)  # replay ticks where we did
        self._handle(self.pipeline.tick(t_ns / 1e9))
        self.monitor.tick(t_ns / 1e9, self.pipeline.coordinator, link.bytes_in if link else 0)
        self._maybe_recompute_nodemap()
        self._arm_due_tick()

    # --- event fan-out: one handler per event type -------------------------------------
    def _on(self, kind: type[E], handler: Callable[[E], None]) -> None:
        self._handlers[kind] = handler

    def handled_event_types(self) -> frozenset[type[Any]]:
        """The event types with a handler (every type of gateway.core.events.Event)."""
        return frozenset(self._handlers)

    def _handle(self, events: list[Event]) -> None:
        for ev in events:
            try:
                self.monitor.event(ev)
                self._handlers[type(ev)](ev)
            except Exception:  # a handler bug must not stop the data path
                self.counters["handler_errors"] += 1
                log.exception("error while handling %s", type(ev).__name__)

    def _send_frame(self, ev: SendFrame) -> None:
        raw = encode_frame(ev.frame, api_mode=self.settings.serial.api_mode)
        if self.link is not None and self.link.write(raw):
            t_ns = self.now_ns()
            if self.capture is not None:
                self.capture.write("tx", raw, mono_ns=t_ns)
            self._handle(self.pipeline.feed_sent(t_ns / 1e9, ev.frame))

    def _group_closed(self, ev: GroupClosed) -> None:
        rec = group_record(ev.group)
        self.counters["groups"] += 1
        data = self.store.add_group(rec)  # encoded once: the store's bytes are what goes out
        self._publish(EncodedRecord(rec, data) if self._subscribers else rec)

    def _pose_estimated(self, ev: PoseEstimated) -> None:
        """A closed group's pose is stored and published; a provisional one (settings
        `provisional_poses`) only published: WebSocket and MQTT, never the store or REST."""
        pose = ev.pose_record()
        data = None
        if not ev.provisional:
            self.counters["poses"] += 1
            data = self.store.add_pose(pose)
        self._publish(EncodedRecord(pose, data) if self._subscribers else pose)

    def _node_changed(self, node: int, t: float) -> None:
        self._publish({"type": "node", "node": node, "t": t})

    def _camera_changed(self, ev: CameraChanged) -> None:
        old = CAMERA_NAMES.get(ev.old, str(ev.old))
        new = CAMERA_NAMES.get(ev.new, str(ev.new))
        if ev.new == L.PIXY_NONE:
            log.warning(
                "node %d lost its camera (was %s): no detections until it is back",
                ev.node_id,
                old,
            )
        else:
            log.info("node %d camera: %s (was %s)", ev.node_id, new, old)

    def _coordinator_checked(self, ev: CoordinatorChecked) -> None:
        for w in ev.warnings:
            log.warning("%s", w)

    def _payload_rejected(self, ev: PayloadRejected) -> None:
        self.counters["payload_rejected"] += 1
        log.warning("rejected payload from %016X: %s", ev.src64, ev.error)

    # --- lifecycle ----------------------------------------------------------------------
    async def run(self, stop: asyncio.Event, serve_http: bool = True) -> None:
        self._loop = asyncio.get_running_loop()
        s = self.settings
        if s.capture_dir is not None:
            s.capture_dir.mkdir(parents=True, exist_ok=True)
            stamp = time.strftime("%Y%m%dT%H%M%S")
            meta = {
                "source": "gateway",
                "version": __version__,
                "port": self.port,
                "api_mode": s.serial.api_mode,
                "baud": s.serial.baud,
                "sync": s.sync.mode,
                "sync_period_s": s.sync.period_s,
                "broadcast": s.sync.use_broadcast,
                "latency_timer_ms": s.serial.latency_timer_ms,
                "time_base": "mono_ns = gateway time in ns since the service started",
                "started_wall_ns": time.time_ns(),
            }
            self.capture = CaptureWriter(s.capture_dir / f"capture-{stamp}.wcap", meta)
        self.link = SerialLink(
            self.port,
            s.serial.baud,
            s.serial.rtscts,
            s.serial.reconnect_s,
            self.on_chunk,
            self.now_ns,
            reopen_check=self.port_check,
        )
        self.link.start()
        self._handle(self.pipeline.start(self.now()))
        server_task = None
        if serve_http:
            server = self._http_server()
            server_task = asyncio.create_task(self._serve_http(server, stop))
            # READY=1 means the API answers: wait for uvicorn to listen (or fail to).
            while not server.started and not server_task.done():
                await asyncio.sleep(0.01)
            if not server.started:
                self.link.close()
                raise OSError(
                    f"nothing could listen on {s.http.host}:{s.http.port} "
                    "(in use by another program?)"
                )
        mqtt_task = asyncio.create_task(self.mqtt.run(JsonViews(self), stop)) if self.mqtt else None
        sd_notify("READY=1")
        self._log_start(serve_http)
        next_flush = self.now() + FLUSH_S
        try:
            while not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), TICK_S)
                self._tick()
                if self.now() >= next_flush:
                    self.store.flush()
                    next_flush = self.now() + FLUSH_S
                    if self.link.alive() and self.liveness.progressing():
                        sd_notify("WATCHDOG=1")
        finally:
            sd_notify("STOPPING=1")
            self._stopping = True
            if self._due_tick is not None:
                self._due_tick.cancel()
            self.link.close()
            # the reader thread is joined: what it handed over before it stopped is queued on
            # the loop; let it run, so those bytes are captured and processed, not dropped
            # against a closed capture
            await asyncio.sleep(0)
            self._handle(self.pipeline.finish())
            self.store.flush(wait=5.0)  # the writer thread commits; a full disk ends the wait
            if self.capture is not None:
                self.capture.close()
            if server_task is not None:
                await server_task
            if mqtt_task is not None:
                await mqtt_task
            self._nodemap_live.pool.shutdown(wait=False, cancel_futures=True)

    def _log_start(self, serve_http: bool) -> None:
        s = self.settings
        fusion = self.pipeline.fusion
        cams = (
            f"{len(fusion.cameras)} calibrated cameras, method {s.method}"
            if fusion is not None
            else "no cameras (--cameras CAMERAS.json): groups only, no poses"
        )
        http = f"http://{s.http.host}:{s.http.port}/" if serve_http else "no HTTP"
        log.info(
            "gateway up: %s; serial %s at %d baud, AP=%d; sync %s (%s beacons every %g s); %s",
            http,
            self.port,
            s.serial.baud,
            s.serial.api_mode,
            s.sync.mode,
            "broadcast" if s.sync.use_broadcast else "unicast",
            s.sync.period_s,
            cams,
        )
        exposed = exposure_warning(s.http.host, s.http.token) if serve_http else None
        if exposed:
            log.warning("%s", exposed)

    def _http_server(self) -> Any:
        import uvicorn

        from gateway.api.app import create_app
        from gateway.api.guards import allowed_host_names

        http = self.settings.http
        app = create_app(
            self,
            token=http.token,
            max_body_bytes=http.max_body_bytes,
            allowed_hosts=allowed_host_names(http.host, http.allowed_hosts),
        )
        config = uvicorn.Config(
            app,
            host=self.settings.http.host,
            port=self.settings.http.port,
            log_level="warning",
            lifespan="off",
        )
        return uvicorn.Server(config)

    async def _serve_http(self, server: Any, stop: asyncio.Event) -> None:
        """Serve until `stop`; returns early when uvicorn cannot start (port in use)."""

        async def serve() -> None:
            with contextlib.suppress(SystemExit):  # uvicorn's answer to a failed startup
                await server.serve()

        serving = asyncio.create_task(serve())
        stopping = asyncio.create_task(stop.wait())
        await asyncio.wait({serving, stopping}, return_when=asyncio.FIRST_COMPLETED)
        server.should_exit = True
        await serving
        stopping.cancel()


class JsonViews:
    """The service's views as the JSON records the REST API sends (what the MQTT bridge,
    gateway/mqtt.py BridgeRuntime, publishes), and its event stream."""

    def __init__(self, service: GatewayService) -> None:
        self._service = service

    def health(self) -> dict[str, Any]:
        return self._service.health().model_dump(mode="json")

    def nodes(self) -> list[dict[str, Any]]:
        return [n.model_dump(mode="json") for n in self._service.nodes()]

    def nodemap(self) -> dict[str, Any] | None:
        nm = self._service.nodemap()
        return nm.model_dump(mode="json") if nm is not None else None

    def subscribe(self) -> asyncio.Queue[dict[str, Any]]:
        return self._service.subscribe()

    def unsubscribe(self, queue: asyncio.Queue[dict[str, Any]]) -> None:
        self._service.unsubscribe(queue)


def _ignore(_ev: object) -> None:
    return None


class _ServedMap:
    """How the map the service serves was computed (this run)."""

    __slots__ = ("at_s", "counts", "duration_s", "method", "trigger", "utc")

    def __init__(
        self,
        trigger: Literal["auto", "request"],
        method: str,
        at_s: float,
        utc: str,
        duration_s: float,
        counts: MeasuredCounts,
    ) -> None:
        self.trigger, self.method, self.at_s, self.utc = trigger, method, at_s, utc
        self.duration_s, self.counts = duration_s, counts


class _LiveNodeMap:
    """The live node map's state, owned by the loop (the worker thread only computes)."""

    def __init__(self) -> None:
        self.rule = RecomputeRule()
        self.pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="nodemap")
        self.method: str = DEFAULT_NODEMAP_METHOD  # the rule uses the method last asked for
        self.dirty = False  # measurements arrived since the rule was last evaluated
        self.next_check = 0.0
        self.running = 0
        self.last_ended: float | None = None
        self.computed_from: MeasuredSet | None = None
        self.computations = 0
        self.failures = 0
        self.last_error: str | None = None
        self.served: _ServedMap | None = None


def _counts(measured: MeasuredSet) -> MeasuredCounts:
    return MeasuredCounts(
        nodes=measured.nodes,
        ranged_nodes=measured.ranged_nodes,
        ranged_pairs=len(measured.ranges),
        sightings=measured.total_sightings,
    )


def _running_loop() -> asyncio.AbstractEventLoop | None:
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None


def exposure_warning(host: str, token: str | None) -> str | None:
    """One sentence when the API is served beyond this machine without a token: anyone who can
    reach the address reads the poses and recomputes the node map. None otherwise."""
    if token is not None:
        return None
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host == "localhost"
    if loopback:
        return None
    return (
        f"the API listens on {host} without a token: anyone who can reach it reads the poses "
        "and can recompute the node map; set http.token (WMSN_HTTP__TOKEN) or bind 127.0.0.1"
    )
