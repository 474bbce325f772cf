"""The live service with the bridge beside its HTTP server, to a real Mosquitto.

The service and the bridge run on one asyncio loop, started the way `run` would start them
(`asyncio.gather(service.run(stop), MqttBridge(settings.mqtt).run(service, stop))`). In the
first test the test plays the XBee coordinator, writing real API frames into a pty; in the
second the emulator does, as `demo` runs it (its own process behind a pty, cameras calibrated
from its boards), so real fused poses flow. What the broker gets is compared with what the
same service sends on its real WebSocket and answers over real HTTP."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets.sync.client
from mqtt_broker import Broker, Subscriber, free_port, wait_until

from gateway.config import load_settings
from gateway.mqtt import MqttBridge
from gateway.service import GatewayService, JsonViews
from protocol import layout as L
from protocol.messages import Block, DetectionReport, KeyFrame, SyncBeacon, decode, encode
from protocol.xbee import FrameDecoder, ReceivePacket, TransmitRequest, encode_frame

pytestmark = pytest.mark.slow  # an end-to-end run of real processes

ADDRESSES = {1: 0x0013A20040000001, 2: 0x0013A20040000002}
# Fields that change every second (clock estimates, ages, the beacons of each sync round).
VOLATILE = {"age_s", "beacon_age_s", "offset_ms", "rate_ppm", "jitter_ms", "pairs", "synced"}
VOLATILE |= {"beacons_sent", "beacons_delivered", "beacons_failed"}


def report_frame(node: int, seq: int, t_ms: int, x: int) -> bytes:
    blocks = (Block(1, x, 100, 20, 30),)
    flags = L.DR_FLAG_PIXY_OK | L.DR_FLAG_SYNCED | L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID
    report = DetectionReport(
        node, seq, 1, 1000, flags, (KeyFrame(t_ms, blocks), KeyFrame(t_ms + 500, blocks))
    )
    packet = ReceivePacket(ADDRESSES[node], 0x1000 + node, 0x01, encode(report))
    return encode_frame(packet, api_mode=2)


@dataclass
class Live:
    service: GatewayService
    bridge: MqttBridge
    base: str


@contextlib.contextmanager
def live_gateway(port: str, **options: Any) -> Iterator[Live]:
    """GatewayService on `port` and the bridge, on one loop in a thread, as `run` starts them."""
    settings = load_settings(None, **{"serial.port": port, "http.port": free_port(), **options})
    service = GatewayService(settings, port=port)
    bridge = MqttBridge(settings.mqtt)
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()

    async def main() -> None:
        await asyncio.gather(service.run(stop), bridge.run(JsonViews(service), stop))

    thread = threading.Thread(target=loop.run_until_complete, args=(main(),))
    thread.start()
    base = f"http://127.0.0.1:{settings.http.port}"

    def http_up() -> bool:
        try:
            return httpx.get(base + "/api/v1/health", timeout=1.0).status_code == 200
        except httpx.TransportError:
            return False

    try:
        wait_until(http_up, "the HTTP server")
        yield Live(service, bridge, base)
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(timeout=15)
        loop.close()
    assert not thread.is_alive()


def mqtt_options(broker: Broker, tmp_path: Path, prefix: str) -> dict[str, Any]:
    return {
        "database": tmp_path / "gw.sqlite3",
        "mqtt.enabled": True,
        "mqtt.port": broker.port,
        "mqtt.topic_prefix": prefix,
        "mqtt.reconnect_min_s": 0.1,
        "mqtt.state_interval_s": 0.2,
    }


@pytest.fixture
def pty() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


def beacon_time_ms(master: int, timeout: float = 5.0) -> int:
    """The gateway time in the first sync beacon the service writes on the pty."""
    decoder = FrameDecoder(api_mode=2)
    end = time.monotonic() + timeout
    os.set_blocking(master, False)
    while time.monotonic() < end:
        try:
            frames = decoder.feed(os.read(master, 4096))
        except BlockingIOError:
            time.sleep(0.02)
            continue
        for f in frames:
            if isinstance(f, TransmitRequest):
                beacon = decode(f.data)
                if isinstance(beacon, SyncBeacon):
                    return int(beacon.gateway_time_ms)
    raise AssertionError("the service wrote no sync beacon")


def test_nodes_groups_and_health_of_the_live_service_reach_the_broker(
    broker: Broker,
    pty: tuple[int, str],
    tmp_path: Path,
    subscribe: Callable[..., Subscriber],
) -> None:
    master, port = pty
    options = mqtt_options(broker, tmp_path, "site/room1")
    options.update({"sync.mode": "coarse", "sync.period_s": 1.0, "mqtt.groups": True})
    with live_gateway(port, **options) as live:
        check_nodes_groups_and_health(live, master, subscribe("site/room1/#"))


def check_nodes_groups_and_health(live: Live, master: int, sub: Subscriber) -> None:
    wait_until(lambda: live.bridge.connected, "the bridge to connect")
    os.write(master, report_frame(1, 1, 0, 100))  # node 1 joins; the service beacons it
    now_ms = beacon_time_ms(master)
    ws_url = live.base.replace("http", "ws") + "/api/v1/ws"
    with websockets.sync.client.connect(ws_url) as ws:
        # Two nodes see the same two key-frame instants, one second ahead of now.
        k0 = (now_ms // 1000 + 1) * 1000
        os.write(master, report_frame(1, 2, k0 + 3, 100))
        os.write(master, report_frame(2, 1, k0 + 11, 140))
        ws_groups: dict[int, str] = {}
        while not {k0 // 500, k0 // 500 + 1} <= ws_groups.keys():
            text = ws.recv(timeout=15)
            assert isinstance(text, str)
            if json.loads(text)["type"] == "group":
                ws_groups[json.loads(text)["index"]] = text

    # The retained node records follow the service's state (every state_interval_s).
    reports = {1: 2, 2: 1}
    seen: dict[str, dict[str, object]] = {}
    mqtt_groups: dict[int, bytes | bytearray] = {}

    def complete() -> bool:
        nodes_done = all(
            seen.get(f"site/room1/nodes/{n}", {}).get("reports") == r for n, r in reports.items()
        )
        return nodes_done and "site/room1/health" in seen and ws_groups.keys() <= mqtt_groups.keys()

    while not complete():
        msg = sub.next(timeout=15)
        if msg.topic == "site/room1/status":
            assert msg.payload == b"online"
        elif msg.topic == "site/room1/robots/1/group":
            mqtt_groups[json.loads(msg.payload)["index"]] = msg.payload
        else:
            seen[msg.topic] = json.loads(msg.payload)

    # The groups are the WebSocket's records, byte for byte.
    for index, text in ws_groups.items():
        assert mqtt_groups[index] == text.encode("utf-8")
    # The node records are the REST records (but for the fields that age every second).
    for node in (1, 2):
        rest = httpx.get(f"{live.base}/api/v1/nodes/{node}").json()
        mqtt = seen[f"site/room1/nodes/{node}"]
        assert mqtt.keys() == rest.keys()
        assert {k: v for k, v in mqtt.items() if k not in VOLATILE} == {
            k: v for k, v in rest.items() if k not in VOLATILE
        }
    assert seen["site/room1/nodes/2"]["address64"] == f"{ADDRESSES[2]:016X}"
    assert seen["site/room1/health"].keys() == httpx.get(live.base + "/api/v1/health").json().keys()
    # Nothing the service published was dropped for the bridge.
    assert live.service.counters["events_dropped_slow_clients"] == 0
    assert live.bridge.stats()["dropped_oldest"] == 0


def test_poses_of_the_emulated_room_reach_the_broker_as_the_websocket_sends_them(
    broker: Broker, tmp_path: Path, subscribe: Callable[..., Subscriber]
) -> None:
    """The whole chain: the emulator behind a pty, cameras calibrated from its boards, fusion."""
    from gateway.commands.demo import calibrate
    from gateway.emulator.process import EmulatorProcess

    obs, cameras = tmp_path / "OBS.json", tmp_path / "CAMERAS.json"
    emu = EmulatorProcess("paper-room1", 0, 2, 115200, "fine", calibration_obs=obs)
    try:
        calibrate(obs, cameras)
        sub = subscribe("room/+/robots/+/pose")
        options = {**mqtt_options(broker, tmp_path, "room/one"), "cameras": cameras}
        with live_gateway(emu.path, **options) as live:
            ws_url = live.base.replace("http", "ws") + "/api/v1/ws"
            with websockets.sync.client.connect(ws_url) as ws:
                ws_poses: dict[tuple[int, int], str] = {}
                while len(ws_poses) < 3:
                    text = ws.recv(timeout=30)
                    assert isinstance(text, str)
                    event = json.loads(text)
                    if event["type"] == "pose":
                        ws_poses[event["robot"], event["index"]] = text
            # (A key frame's pose may come again when a late view revises its group.)
            mqtt_poses: dict[tuple[int, int], list[bytes | bytearray]] = {}
            while not ws_poses.keys() <= mqtt_poses.keys():
                msg = sub.next(timeout=15)
                pose = json.loads(msg.payload)
                assert msg.topic == f"room/one/robots/{pose['robot']}/pose"
                mqtt_poses.setdefault((pose["robot"], pose["index"]), []).append(msg.payload)

            # REST reads what the service has stored (one page of up to 1000, newest first).
            def stored_poses() -> dict[tuple[int, int], list[object]]:
                out: dict[tuple[int, int], list[object]] = {}
                for robot in {r for r, _ in mqtt_poses}:
                    for p in httpx.get(
                        f"{live.base}/api/v1/robots/{robot}/poses?limit=1000"
                    ).json():
                        out.setdefault((p["robot"], p["index"]), []).append(p)
                return out

            wait_until(lambda: mqtt_poses.keys() <= stored_poses().keys(), "REST to keep them")
            stored = stored_poses()
    finally:
        emu.close()
    # Byte for byte the WebSocket's messages; and closed groups' poses as REST keeps them
    # (stored before sent); provisional ones (settings provisional_poses) are never stored.
    for key, text in ws_poses.items():
        assert text.encode("utf-8") in mqtt_poses[key]
    for key, payloads in mqtt_poses.items():
        for pose in map(json.loads, payloads):
            assert (pose in stored[key]) is not pose["provisional"]
