"""WebSocket clients that send what the stream does not expect, against the real gateway.

A client that sends a binary frame (or any text) is read and ignored: no traceback in the log,
its poses keep coming, and its subscription ends when it closes, so nothing keeps filling a
queue nobody reads. Every message is JSON without NaN or Infinity.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import websockets.sync.client
from gateway_process import Coordinator, Gateway
from live_gateway import wait_for


def _clients(gw: Gateway) -> int:
    health = gw.get("/health")
    assert health is not None
    return int(health["service"]["websocket_clients"])


def _poses_after(ws: Any, coordinator: Coordinator) -> list[dict[str, Any]]:
    """Reports for the next two report periods; the poses the stream gives for them."""
    start = (coordinator.gateway_ms() // 1000 + 1) * 1000
    coordinator.send_reports(start)
    coordinator.send_reports(start + 1000)
    want = {start // 500, start // 500 + 1, start // 500 + 2, start // 500 + 3}
    got: list[dict[str, Any]] = []
    while not want <= {p["index"] for p in got}:
        text = ws.recv(timeout=30)
        assert isinstance(text, str)
        ev = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
        if ev.get("type") == "pose":
            got.append(ev)
    return got


def test_a_client_sending_binary_frames_keeps_its_stream_and_leaves_no_subscription(
    tmp_path: Path,
) -> None:
    coordinator = Coordinator()
    gw = Gateway(coordinator, tmp_path).start()
    try:
        url = gw.base.replace("http", "ws") + "/ws"
        with websockets.sync.client.connect(url) as ws:
            wait_for(lambda: _clients(gw) == 1, "the client's subscription")
            coordinator.send_reports(0)  # the nodes become known: beacons start
            ws.send(b"\x00\x01binary")
            ws.send("hello")
            assert _poses_after(ws, coordinator)  # still streaming after both
        wait_for(lambda: _clients(gw) == 0, "the subscription to end with the client")
        log = gw.log_text()
        assert "Traceback" not in log and "KeyError" not in log, log
    finally:
        gw.stop()
        coordinator.close()
