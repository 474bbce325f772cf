"""The live service over a real pty with the bridge beside its HTTP server, to a real Mosquitto.

The test plays the XBee coordinator: it writes real API frames into the pty master. The
service and the bridge run on one asyncio loop, started the way `run` would start them
(`asyncio.gather(service.run(stop), MqttBridge(settings.mqtt).run(service, stop))`). What the
broker gets is compared with what the same service answers over real HTTP.
"""

from __future__ import annotations

import asyncio
import json
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import websockets.sync.client
from conftest import Broker, Subscriber, free_port, wait_until

from gateway.config import load_settings
from gateway.mqtt import MqttBridge
from gateway.service import GatewayService
from protocol import layout as L
from protocol.messages import Block, DetectionReport, KeyFrame, SyncBeacon, decode, encode
from protocol.xbee import FrameDecoder, ReceivePacket, TransmitRequest, encode_frame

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
    master: int
    base: str


@pytest.fixture
def live(tmp_path: Path, broker: Broker) -> Iterator[Live]:
    master, slave = os.openpty()
    port = os.ttyname(slave)
    settings = load_settings(
        None,
        **{
            "serial.port": port,
            "sync.mode": "coarse",
            "sync.period_s": 1.0,
            "http.port": free_port(),
            "database": tmp_path / "gw.sqlite3",
            "mqtt.enabled": True,
            "mqtt.port": broker.port,
            "mqtt.topic_prefix": "site/room1",
            "mqtt.groups": True,
            "mqtt.reconnect_min_s": 0.1,
            "mqtt.state_interval_s": 0.2,
        },
    )
    service = GatewayService(settings, port=port)
    bridge = MqttBridge(settings.mqtt)
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()

    async def main() -> None:
        await asyncio.gather(service.run(stop), bridge.run(service, stop))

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
        yield Live(service, bridge, master, base)
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(timeout=15)
        loop.close()
        os.close(master)
        os.close(slave)
    assert not thread.is_alive()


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
    live: Live, subscribe: Callable[..., Subscriber]
) -> None:
    sub = subscribe("site/room1/#")
    wait_until(lambda: live.bridge.connected, "the bridge to connect")
    os.write(live.master, report_frame(1, 1, 0, 100))  # node 1 joins; the service beacons it
    now_ms = beacon_time_ms(live.master)
    ws_url = live.base.replace("http", "ws") + "/api/v1/ws"
    with websockets.sync.client.connect(ws_url) as ws:
        # Two nodes see the same two key-frame instants, one second ahead of now.
        k0 = (now_ms // 1000 + 1) * 1000
        os.write(live.master, report_frame(1, 2, k0 + 3, 100))
        os.write(live.master, report_frame(2, 1, k0 + 11, 140))
        ws_groups: dict[int, str] = {}
        while not {k0 // 500, k0 // 500 + 1} <= ws_groups.keys():
            text = ws.recv(timeout=15)
            assert isinstance(text, str)
            if json.loads(text)["type"] == "group":
                ws_groups[json.loads(text)["index"]] = text

    seen: dict[str, dict[str, object]] = {}
    mqtt_groups: dict[int, bytes] = {}
    # The retained node records follow the service's state (every state_interval_s).
    reports = {1: 2, 2: 1}
    seen: dict[str, dict[str, object]] = {}
    mqtt_groups: dict[int, bytes] = {}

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
