"""The live gateway: serial port <-> core pipeline <-> store, WebSocket and API.

One asyncio loop owns the pipeline. A reader thread blocks on the serial port and hands
each chunk, stamped with its receive time, to the loop; the loop appends it to the capture
(when recording), decodes frames, feeds the pipeline, writes the frames the pipeline asks
for, and fans events out to the store and the WebSocket subscribers. A timer ticks the
pipeline every 100 ms (watermarks, beacons). When the port disappears (USB unplugged,
ttyUSB0 re-enumerated), the reader closes it and reopens it every `reconnect_s` until it
is back; nothing already accepted is lost, and the state is visible in /api/v1/health.

Gateway time is seconds since the service started (time.monotonic), so it never jumps.
Under systemd (Type=notify) the service reports READY=1 once the port and the HTTP server
are up, and pings WATCHDOG=1 while the reader thread is alive.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import serial

from gateway import __version__
from gateway.calibration.camera_files import load_cameras
from gateway.config import Settings
from gateway.core.events import (
    CameraChanged,
    CoordinatorChecked,
    Event,
    GroupClosed,
    MeasurementReceived,
    NodeJoined,
    PayloadRejected,
    SendFrame,
    StatusReceived,
)
from gateway.core.pipeline import Pipeline, PipelineConfig, group_record
from gateway.core.timesync import TimesyncConfig
from gateway.io.capture import CaptureWriter
from gateway.io.doctor import RunMonitor
from gateway.io.store import Store
from gateway.mqtt import MqttBridge
from protocol import layout as L
from protocol.xbee import FrameDecoder, encode_frame

log = logging.getLogger("wmsn.service")

TICK_S = 0.1
FLUSH_S = 0.5


def sd_notify(message: str) -> None:
    """Send a systemd notification when running under Type=notify; no-op otherwise."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.connect(addr)
        s.sendall(message.encode())


class SerialLink:
    """A serial port read by a thread; reopens the port when it goes away."""

    def __init__(
        self,
        port: str,
        baud: int,
        rtscts: bool,
        reconnect_s: float,
        on_chunk: Callable[[int, bytes], None],
        clock: Callable[[], int],
    ) -> None:
        self.port, self.baud, self.rtscts, self.reconnect_s = port, baud, rtscts, reconnect_s
        self._on_chunk = on_chunk
        self._clock = clock
        self._serial: serial.Serial | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="serial-reader", daemon=True)
        self._write_lock = threading.Lock()
        self.connected = False
        self.reconnects = 0
        self.last_error: str | None = None
        self.bytes_in = 0
        self.bytes_out = 0

    def start(self) -> None:
        self._open()
        self._thread.start()

    def _open(self) -> None:
        self._serial = serial.serial_for_url(
            self.port, baudrate=self.baud, rtscts=self.rtscts, timeout=0.05, exclusive=True
        )
        self.connected = True
        self.last_error = None

    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        while not self._stop.is_set():
            ser = self._serial
            if ser is None:
                if self._stop.wait(self.reconnect_s):
                    return
                try:
                    self._open()
                    self.reconnects += 1
                    log.warning("serial port %s is back", self.port)
                except (serial.SerialException, OSError) as exc:
                    self.last_error = str(exc)
                continue
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                log.error("serial port %s failed: %s; reopening", self.port, exc)
                self._drop(str(exc))
                continue
            if data:
                self.bytes_in += len(data)
                self._on_chunk(self._clock(), data)

    def _drop(self, reason: str) -> None:
        self.connected = False
        self.last_error = reason
        ser, self._serial = self._serial, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def write(self, data: bytes) -> bool:
        ser = self._serial
        if ser is None:
            return False
        with self._write_lock:
            try:
                ser.write(data)
            except (serial.SerialException, OSError) as exc:
                self._drop(str(exc))
                return False
        self.bytes_out += len(data)
        return True

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._drop("closed")


def _process_stats() -> dict[str, Any]:
    """Resident memory (MB, /proc/self/statm; peak RSS where there is no /proc), CPU seconds
    (user + system) and threads of this process."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        rss_mb = pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        import resource

        rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3  # kB on Linux
    t = os.times()
    return {
        "rss_mb": round(rss_mb, 1),
        "cpu_s": round(t.user + t.system, 2),
        "threads": threading.active_count(),
    }


class GatewayService:
    """The running gateway; implements gateway.api.runtime.Runtime."""

    def __init__(self, settings: Settings, port: str | None = None) -> None:
        self.settings = settings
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
        self._cameras: dict[str, Any] | None = None
        models = None
        if settings.cameras is not None:
            # CameraFileError (a ValueError naming the file and field) when missing or invalid
            models = load_cameras(settings.cameras)
            self._cameras = json.loads(Path(settings.cameras).read_text())
        self.pipeline = Pipeline(
            PipelineConfig(
                timesync=TimesyncConfig(
                    mode=settings.sync.mode,
                    sync_period_ms=round(settings.sync.period_s * 1000),
                    broadcast=settings.sync.use_broadcast,
                    baud=settings.serial.baud,
                    api_mode=settings.serial.api_mode,
                    usb_latency_timer_ms=settings.serial.latency_timer_ms,
                ),
                cameras=models,
                method=settings.method,
            )
        )
        self.decoder = FrameDecoder(api_mode=settings.serial.api_mode)
        self.capture: CaptureWriter | None = None
        self._subscribers: set[asyncio.Queue[dict[str, Any]]] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._nodemap: dict[str, Any] | None = self.store.document("nodemap")
        self.counters = {
            "chunks": 0,
            "groups": 0,
            "poses": 0,
            "payload_rejected": 0,
            "handler_errors": 0,
            "events_dropped_slow_clients": 0,
        }
        self.link: SerialLink | None = None
        self.monitor = RunMonitor(self.port, settings.serial.baud, settings.serial.api_mode)
        self._queried_reconnects = 0
        self.mqtt: MqttBridge | None = MqttBridge(settings.mqtt) if settings.mqtt.enabled else None

    def now_ns(self) -> int:
        return time.monotonic_ns() - self.t0_ns

    def now(self) -> float:
        return self.now_ns() / 1e9

    # --- Runtime interface --------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        link = self.link
        d = self.decoder.stats
        ok = link is not None and link.connected
        return {
            "status": "ok" if ok else "degraded",
            "version": __version__,
            "uptime_s": round(self.now(), 3),
            "process": _process_stats(),
            "mqtt": self.mqtt.stats() if self.mqtt is not None else None,
            "coordinator": self.pipeline.coordinator.state(),
            "serial": {
                "port": self.port,
                "connected": ok,
                "reconnects": link.reconnects if link else 0,
                "last_error": link.last_error if link else None,
                "bytes_in": link.bytes_in if link else 0,
                "bytes_out": link.bytes_out if link else 0,
            },
            "decoder": {
                "frames": d.frames,
                "bytes": d.bytes,
                "checksum_errors": d.checksum_errors,
                "discarded_bytes": d.discarded_bytes,
                "oversize_frames": d.oversize_frames,
                "parse_errors": d.parse_errors,
            },
            "pipeline": dataclasses.asdict(self.pipeline.stats),
            "fusion": (
                dataclasses.asdict(self.pipeline.fusion.stats)
                if self.pipeline.fusion is not None
                else None
            ),
            "method": self.settings.method if self.pipeline.fusion is not None else None,
            "service": dict(self.counters),
            "counters": self.pipeline.counters(),  # every stage's counters (Pipeline.counters)
            "store": self.store.stats(),
            "capture": self.capture.stats() if self.capture is not None else None,
            "sync_mode": self.settings.sync.mode,
        }

    def nodes(self) -> list[dict[str, Any]]:
        now = self.now()
        out = []
        for node_id, rec in sorted(self.pipeline.registry.nodes.items()):
            clock = self.pipeline.timesync.clock_state(node_id, now)
            item: dict[str, Any] = {
                "node": node_id,
                "address64": f"{rec.src64:016X}",
                "address16": f"{rec.src16:04X}",
                "first_seen": round(rec.first_seen, 3),
                "last_seen": round(rec.last_seen, 3),
                "age_s": round(now - rec.last_seen, 3),
                "messages": rec.messages,
                "reports": rec.reports,
                "duplicates": rec.duplicates,
                "reboots": rec.reboots,
                "beacons_sent": rec.beacons_sent,
                "beacons_delivered": rec.beacons_delivered,
                "beacons_failed": rec.beacons_failed,
                "synced": rec.last_report_synced,
            }
            if clock is not None:
                item.update(_clock_fields(clock))
            if rec.status is not None:
                s = rec.status
                item["status"] = {
                    "firmware": f"{s.fw_major}.{s.fw_minor}",
                    "uptime_ms": s.uptime_ms,
                    "free_ram": s.free_ram,
                    "pixy_type": s.pixy_type,
                    "tx_failures": s.tx_failures,
                    "pixy_errors": s.pixy_errors,
                }
            out.append(item)
        return out

    def nodemap(self) -> dict[str, Any] | None:
        return self._nodemap

    def recompute_nodemap(self, method: str) -> dict[str, Any]:
        from gateway.calibration.nodemap import calibrate_nodes

        # FastAPI runs this in a worker thread: read the registry on the loop that owns it.
        meas = self._on_loop(lambda: measurements_from_registry(self.pipeline.registry))
        if len(meas["nodes"]) < 3 or not meas["ranges"]:
            raise ValueError("not enough ranging measurements for a node map (need 3 nodes)")
        result = calibrate_nodes(meas, method=method).to_json()
        self._nodemap = result
        self.store.put_document("nodemap", result, self.now())
        self.store.flush()
        event = {"type": "nodemap", **result}
        self._on_loop(lambda: self._publish(event))
        return result

    def _on_loop(self, fn: Callable[[], Any]) -> Any:
        """Run `fn` on the service's loop thread (at once when already there) and return its
        result: the pipeline's state and the subscriber queues belong to that thread."""
        loop = self._loop
        if loop is None or not loop.is_running() or _running_loop() is loop:
            return fn()

        async def call() -> Any:
            return fn()

        return asyncio.run_coroutine_threadsafe(call(), loop).result(timeout=30)

    def cameras(self) -> dict[str, Any] | None:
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
            loop.call_soon_threadsafe(self._process_chunk, rx_ns, data)

    def _process_chunk(self, rx_ns: int, data: bytes) -> None:
        self.counters["chunks"] += 1
        if self.capture is not None:
            self.capture.write("rx", data, mono_ns=rx_ns)
        rx_time = rx_ns / 1e9
        for frame in self.decoder.feed(data):
            self.monitor.frame(rx_time, frame)
            self._handle(self.pipeline.feed_received(rx_time, frame))

    def _tick(self) -> None:
        link = self.link
        if link is not None and link.connected and link.reconnects != self._queried_reconnects:
            self._queried_reconnects = link.reconnects  # the port is back: ask again
            self._handle(self.pipeline.start(self.now()))
        t_ns = self.now_ns()
        if self.capture is not None:
            self.capture.write("tick", b"", mono_ns=t_ns)  # replay ticks where we did
        self._handle(self.pipeline.tick(t_ns / 1e9))
        self.monitor.tick(t_ns / 1e9, self.pipeline.coordinator, link.bytes_in if link else 0)

    def _handle(self, events: list[Event]) -> None:
        for ev in events:
            try:
                self._handle_one(ev)
            except Exception:  # a handler bug must not stop the data path
                self.counters["handler_errors"] += 1
                log.exception("error while handling %s", type(ev).__name__)

    def _handle_one(self, ev: Event) -> None:
        self.monitor.event(ev)
        if isinstance(ev, SendFrame):
            raw = encode_frame(ev.frame, api_mode=self.settings.serial.api_mode)
            if self.link is not None and self.link.write(raw):
                t_ns = self.now_ns()
                if self.capture is not None:
                    self.capture.write("tx", raw, mono_ns=t_ns)
                self._handle(self.pipeline.feed_sent(t_ns / 1e9, ev.frame))
        elif isinstance(ev, GroupClosed):
            rec = group_record(ev.group)
            self.counters["groups"] += 1
            self.store.add_group(rec)
            self._publish(rec)
        elif isinstance(ev, NodeJoined | StatusReceived):
            node = ev.node_id if isinstance(ev, NodeJoined) else ev.status.node_id
            self._publish({"type": "node", "node": node, "t": ev.time})
        elif isinstance(ev, CameraChanged):
            names = {L.PIXY_NONE: "none", L.PIXY_CMUCAM5: "Pixy (CMUcam5)", L.PIXY_PIXY2: "Pixy2"}
            old, new = names.get(ev.old, str(ev.old)), names.get(ev.new, str(ev.new))
            if ev.new == L.PIXY_NONE:
                log.warning(
                    "node %d lost its camera (was %s): no detections until it is back",
                    ev.node_id,
                    old,
                )
            else:
                log.info("node %d camera: %s (was %s)", ev.node_id, new, old)
        elif isinstance(ev, MeasurementReceived):
            pass  # kept by the registry; the node map is recomputed on request
        elif isinstance(ev, CoordinatorChecked):
            for w in ev.warnings:
                log.warning("%s", w)
        elif isinstance(ev, PayloadRejected):
            self.counters["payload_rejected"] += 1
            log.warning("rejected payload from %016X: %s", ev.src64, ev.error)
        record = getattr(ev, "pose_record", None)
        if callable(record):
            pose = record()
            self.counters["poses"] += 1
            self.store.add_pose(pose)
            self._publish(pose)

    # --- lifecycle ----------------------------------------------------------------------
    async def run(self, stop: asyncio.Event, serve_http: bool = True) -> None:
        self._loop = asyncio.get_running_loop()
        if self.settings.capture_dir is not None:
            self.settings.capture_dir.mkdir(parents=True, exist_ok=True)
            stamp = time.strftime("%Y%m%dT%H%M%S")
            meta = {
                "source": "gateway",
                "version": __version__,
                "port": self.port,
                "api_mode": self.settings.serial.api_mode,
                "baud": self.settings.serial.baud,
                "sync": self.settings.sync.mode,
                "time_base": "mono_ns = gateway time in ns since the service started",
                "started_wall_ns": time.time_ns(),
            }
            self.capture = CaptureWriter(self.settings.capture_dir / f"capture-{stamp}.wcap", meta)
        self.link = SerialLink(
            self.port,
            self.settings.serial.baud,
            self.settings.serial.rtscts,
            self.settings.serial.reconnect_s,
            self.on_chunk,
            self.now_ns,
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
                http = self.settings.http
                raise OSError(
                    f"nothing could listen on {http.host}:{http.port} (in use by another program?)"
                )
        mqtt_task = asyncio.create_task(self.mqtt.run(self, stop)) if self.mqtt else None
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
                    if self.link.alive():
                        sd_notify("WATCHDOG=1")
        finally:
            sd_notify("STOPPING=1")
            self.link.close()
            self._handle(self.pipeline.finish())
            self.store.flush(wait=5.0)  # the writer thread commits; a full disk ends the wait
            if self.capture is not None:
                self.capture.close()
            if server_task is not None:
                await server_task
            if mqtt_task is not None:
                await mqtt_task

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

    def _http_server(self) -> Any:
        import uvicorn

        from gateway.api.app import create_app

        app = create_app(self, token=self.settings.http.token)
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


def _clock_fields(clock: Any) -> dict[str, Any]:
    fields = {}
    for name in ("offset_ms", "rate_ppm", "jitter_ms", "beacon_age_s", "synced", "pairs"):
        value = getattr(clock, name, None)
        if value is not None:
            fields[name] = round(value, 3) if isinstance(value, float) else value
    return fields


def measurements_from_registry(registry: Any) -> dict[str, Any]:
    """MEAS.json (docs/nodemap.md) from the newest ranging and vision rounds kept per node."""
    nodes: list[int] = []
    ranges: list[list[float]] = []
    vision: list[dict[str, Any]] = []
    compass: dict[str, float] = {}
    for node_id, rec in sorted(registry.nodes.items()):
        if not rec.ranging and not rec.vision:
            continue
        nodes.append(node_id)
        for part in rec.ranging.values():
            for e in part.entries:
                ranges.append([node_id, e.neighbour, e.distance_mm / 1000.0])
        seen: list[list[float]] = []
        for part in rec.vision.values():
            seen.extend([e.range_mm / 1000.0, e.bearing / L.ANGLE_SCALE] for e in part.entries)
            if part.compass is not None:
                compass[str(node_id)] = part.compass / L.ANGLE_SCALE
        if rec.vision:
            vision.append({"node": node_id, "seen": seen})
    known = set(nodes)
    ranges = [r for r in ranges if r[1] in known]
    out: dict[str, Any] = {"nodes": nodes, "ranges": ranges, "vision": vision}
    if compass:
        out["compass"] = compass
    return out


def _running_loop() -> asyncio.AbstractEventLoop | None:
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None
