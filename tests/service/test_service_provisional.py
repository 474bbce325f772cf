"""Provisional poses through the live service: the WebSocket gets a pose at the second view,
then the closed group's; the store (REST, SQLite) only the closed group's."""

from __future__ import annotations

import contextlib
import json
import sqlite3
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets.sync.client
from live_gateway import write_camera_models
from test_service_pty import start_service

from gateway.geometry.camera import CameraModel
from protocol import layout as L
from protocol.messages import Block, DetectionReport, KeyFrame, SyncBeacon, decode, encode
from protocol.xbee import ReceivePacket, TransmitRequest

F = 160.0 / np.tan(np.radians(30.0))
ROBOT = np.array([1.6, 2.0, 0.75])
ADDRESSES = {n: 0x0013A20040000000 + n for n in (1, 2, 3)}


def _camera(center: tuple[float, float, float]) -> CameraModel:
    target = (1.8, 2.25, 0.7)
    return CameraModel.looking_at(center, target, (F, F), (160.0, 100.0), (0.0,) * 5, (320, 200))


CAMERAS = {
    1: _camera((0.15, 0.15, 2.3)),
    2: _camera((3.45, 0.15, 2.3)),
    3: _camera((1.8, 4.3, 2.3)),
}


def _report(node: int, seq: int, t_ms: int, robot: bool = True) -> ReceivePacket:
    u, v = CAMERAS[node].project(ROBOT[None])[0]
    blocks = (Block(1, round(u), round(v), 16, 16),) if robot else ()
    flags = L.DR_FLAG_PIXY_OK | L.DR_FLAG_SYNCED | L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID
    report = DetectionReport(
        node, seq, 1, 1000, flags, (KeyFrame(t_ms, blocks), KeyFrame(t_ms + 500, blocks))
    )
    return ReceivePacket(ADDRESSES[node], 0x1000 + node, 0x01, encode(report))


def test_the_websocket_gets_the_pose_at_two_views_the_store_only_the_closed_groups(
    tmp_path: Path,
) -> None:
    cams = write_camera_models(tmp_path / "cameras.json", CAMERAS)
    with start_service(tmp_path, cameras=cams, method="rls") as running:
        running.send(_report(1, 1, 0, robot=False))
        beacons = [
            decode(f.data) for f in running.read_frames(2.5) if isinstance(f, TransmitRequest)
        ]
        assert beacons and isinstance(beacons[-1], SyncBeacon)
        k0 = (beacons[-1].gateway_time_ms // 1000 + 1) * 1000
        # Every node sees the robot in period k0 (so each can contribute to the next); sent
        # before that period ends, these give no node an arrival history: the group below
        # waits for node 3 (or the watermark, seconds away).
        for node in (1, 2, 3):
            running.send(_report(node, 2, k0 + node))
        k0 += 1000
        index = k0 // 500
        ws_url = running.base.replace("http", "ws") + "/api/v1/ws"
        with websockets.sync.client.connect(ws_url) as ws:
            running.send(_report(1, 3, k0 + 3))
            running.send(_report(2, 3, k0 + 11))
            poses: list[dict[str, Any]] = []

            def receive_until(done: Any) -> None:
                end = time.monotonic() + 10
                while time.monotonic() < end and not done():
                    with contextlib.suppress(TimeoutError):
                        ev = json.loads(ws.recv(timeout=0.5))
                        if ev["type"] == "pose" and ev["index"] == index:
                            poses.append(ev)

            receive_until(lambda: poses)
            assert poses and poses[0]["provisional"] is True and poses[0]["views"] == [1, 2]
            running.send(_report(3, 3, k0 + 7))
            receive_until(lambda: any(not p["provisional"] for p in poses))
        final = [p for p in poses if not p["provisional"]]
        assert len(final) == 1 and final[0]["views"] == [1, 2, 3] and poses[-1] is final[0]
        assert all(p["provisional"] for p in poses[:-1])
        for p in poses:
            assert np.linalg.norm(np.array(p["position"]) - ROBOT) < 0.02  # whole pixels
        got: dict[str, Any] = {}
        for _ in range(40):  # the store commits every 0.5 s
            r = httpx.get(running.base + "/api/v1/robots/1")
            if r.status_code == 200 and r.json()["index"] == index + 1:  # K1 of the reports
                got = r.json()
                break
            time.sleep(0.1)
        assert got["index"] == index + 1 and got["views"] == [1, 2, 3]
        assert got["provisional"] is False
    with sqlite3.connect(tmp_path / "gw.sqlite3") as conn:
        rows = [json.loads(b) for (b,) in conn.execute("SELECT body FROM poses")]
    mine = [r for r in rows if r["index"] == index]
    assert len(mine) == 1 and mine[0]["position"] == final[0]["position"]
    assert not any(r["provisional"] for r in rows)
