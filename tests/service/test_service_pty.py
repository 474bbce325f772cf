"""The live service over a real pseudo-terminal, with the test playing the XBee coordinator.

The test writes real API frames (built with `protocol`) into the pty master; the service
reads the slave with pyserial like a /dev/ttyUSB0. Results are read back over real HTTP
and a real WebSocket on 127.0.0.1, and from the real SQLite file.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets.sync.client
from live_gateway import live_service

from gateway.config import load_settings
from gateway.io.capture import read_capture
from gateway.service import GatewayService
from protocol import layout as L
from protocol.messages import Block, DetectionReport, KeyFrame, SyncBeacon, decode, encode
from protocol.xbee import FrameDecoder, ReceivePacket, TransmitRequest, encode_frame

NODES = {1: 0x0013A20040000001, 2: 0x0013A20040000002}


@dataclass
class Running:
    service: GatewayService
    master: int
    base: str
    decoder: FrameDecoder

    def send(self, frame: ReceivePacket) -> None:
        os.write(self.master, encode_frame(frame, api_mode=2))

    def read_frames(self, timeout: float) -> list[object]:
        out: list[object] = []
        end = time.monotonic() + timeout
        os.set_blocking(self.master, False)
        while time.monotonic() < end:
            try:
                out.extend(self.decoder.feed(os.read(self.master, 4096)))
            except BlockingIOError:
                time.sleep(0.02)
        return out


@contextlib.contextmanager
def start_service(tmp_path: Path, **overrides: object) -> Iterator[Running]:
    """The service on a fresh pty (tests/live_gateway.py), coarse sync with 1 s beacons unless
    `overrides` (as `load_settings` takes them) say otherwise."""
    master, slave = os.openpty()
    options = {"sync.mode": "coarse", "sync.period_s": 1.0, **overrides}
    try:
        with live_service(os.ttyname(slave), tmp_path, **options) as (service, base):
            yield Running(service, master, base, FrameDecoder(api_mode=2))
    finally:
        os.close(master)
        os.close(slave)


@pytest.fixture
def running(tmp_path: Path) -> Iterator[Running]:
    with start_service(tmp_path) as r:
        yield r


def _report(node: int, seq: int, t_ms: int, x: int) -> ReceivePacket:
    blocks = (Block(1, x, 100, 20, 30),)
    flags = L.DR_FLAG_PIXY_OK | L.DR_FLAG_SYNCED | L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID
    report = DetectionReport(
        node, seq, 1, 1000, flags, (KeyFrame(t_ms, blocks), KeyFrame(t_ms + 500, blocks))
    )
    return ReceivePacket(NODES[node], 0x1000 + node, 0x01, encode(report))


def _groups_from(events: list[dict[str, Any]], index: int) -> list[dict[str, Any]]:
    """The group events (decoded JSON) from key-frame `index` on."""
    return [e for e in events if e["type"] == "group" and int(e["index"]) >= index]


def test_service_sends_beacons_groups_reports_and_serves_them(running: Running) -> None:
    # A first report makes node 1 known; the service then beacons it on the pty.
    running.send(_report(1, 1, 0, 100))
    beacons = [
        (f, decode(f.data)) for f in running.read_frames(2.5) if isinstance(f, TransmitRequest)
    ]
    assert beacons, "the service wrote no beacon"
    frame, beacon = beacons[-1]
    assert isinstance(beacon, SyncBeacon)
    assert frame.dest64 == NODES[1] and beacon.node_id == 1
    now_ms = beacon.gateway_time_ms

    with websockets.sync.client.connect(running.base.replace("http", "ws") + "/api/v1/ws") as ws:
        # Two nodes report the same two key-frame instants, one second ahead of now.
        k0 = (now_ms // 1000 + 1) * 1000
        running.send(_report(1, 2, k0 + 3, 100))
        running.send(_report(2, 1, k0 + 11, 140))
        events: list[dict[str, Any]] = []
        end = time.monotonic() + 8
        while time.monotonic() < end and len(_groups_from(events, k0 // 500)) < 2:
            with contextlib.suppress(TimeoutError):
                events.append(json.loads(ws.recv(timeout=0.5)))
    # The first report's own key frames (index 0 and 1) may close while the socket is open
    # (their watermark passes on the service's clock, which a loaded machine makes late).
    groups = _groups_from(events, k0 // 500)
    assert len(groups) >= 2
    first = min(groups, key=lambda g: g["index"])
    assert first["index"] == k0 // 500
    assert sorted(v["node"] for v in first["views"]) == [1, 2]
    assert first["t_u_ms"] == pytest.approx(8.0)

    nodes = httpx.get(running.base + "/api/v1/nodes").json()
    assert [n["node"] for n in nodes] == [1, 2]
    assert nodes[0]["address64"] == f"{NODES[1]:016X}"
    assert nodes[0]["reports"] == 2
    health = httpx.get(running.base + "/api/v1/health").json()
    assert health["serial"]["connected"] is True
    assert health["decoder"]["frames"] == 3
    # This process (the test runs the service in it): its RSS as the kernel counts it.
    statm = Path("/proc/self/statm").read_text().split()
    rss_mb = int(statm[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    assert health["process"]["rss_mb"] == pytest.approx(rss_mb, rel=0.2)
    assert health["process"]["cpu_s"] > 0 and health["process"]["threads"] >= 2
    assert health["decoder"]["checksum_errors"] == 0
    assert httpx.get(running.base + "/api/v1/nodes/9").status_code == 404


def test_garbage_on_the_port_is_counted_and_does_not_stop_the_service(running: Running) -> None:
    os.write(running.master, b"\x7e\x00\x05\x90garbage\x00\x7e\xff" + bytes(range(40)))
    bad = ReceivePacket(NODES[1], 0x1001, 0x01, b"\x01\x01short")
    running.send(bad)
    running.send(_report(1, 1, 0, 100))
    time.sleep(0.8)
    health = httpx.get(running.base + "/api/v1/health").json()
    assert health["pipeline"]["payload_errors"] == 1
    assert health["decoder"]["discarded_bytes"] > 0
    nodes = httpx.get(running.base + "/api/v1/nodes").json()
    assert [n["node"] for n in nodes] == [1]
    assert health["status"] == "ok"


def test_api_token_is_required_when_configured(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from gateway.api.app import create_app

    settings = load_settings(None, **{"database": tmp_path / "gw.sqlite3"})
    service = GatewayService(settings, port="loop://")
    client = TestClient(create_app(service, token="s3cret"))
    assert client.get("/api/v1/health").status_code == 401
    assert client.get("/api/v1/health", headers={"Authorization": "Bearer nope"}).status_code == 401
    ok = client.get("/api/v1/health", headers={"Authorization": "Bearer s3cret"})
    assert ok.status_code == 200 and ok.json()["version"]
    assert client.get("/").status_code == 200  # the dashboard page itself is public


def test_bytes_handed_over_while_the_port_closes_are_captured_and_processed(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # At stop the service closes the port, joining its reader thread; a chunk the thread
    # handed to the loop just before is still queued then. It must reach the capture and the
    # pipeline before they finish, not raise against a closed capture (and be lost).
    report = encode_frame(_report(1, 1, 0, 100), api_mode=2)
    with start_service(tmp_path, capture_dir=tmp_path / "captures") as r:
        link, service = r.service.link, r.service
        assert link is not None
        real_close = link.close

        def close_after_a_last_chunk() -> None:
            handed = service.liveness._handed
            os.write(r.master, report)
            end = time.monotonic() + 10
            while service.liveness._handed == handed and time.monotonic() < end:
                time.sleep(0.005)
            assert service.liveness._handed > handed, "the reader thread handed nothing over"
            real_close()

        link.close = close_after_a_last_chunk  # type: ignore[method-assign]
    assert not [rec for rec in caplog.records if "closed" in rec.getMessage()]
    assert r.service.pipeline.stats.reports == 1
    (path,) = (tmp_path / "captures").glob("*.wcap")
    captured = b"".join(rec.data for rec in read_capture(path).records if rec.direction == "rx")
    assert report in captured
