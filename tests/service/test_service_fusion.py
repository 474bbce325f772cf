"""The live service with CAMERAS.json: groups become poses in WebSocket, REST and SQLite."""

from __future__ import annotations

import contextlib
import json
import sqlite3
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client
from live_gateway import write_camera_models
from test_service_pty import NODES, start_service

from gateway.geometry.camera import CameraModel
from protocol import layout as L
from protocol.messages import Block, DetectionReport, KeyFrame, SyncBeacon, decode, encode
from protocol.xbee import ReceivePacket, TransmitRequest

F = 160.0 / np.tan(np.radians(30.0))
ROBOT = np.array([1.6, 2.0, 0.75])


def _camera(center: tuple[float, float, float], kc: tuple[float, ...]) -> CameraModel:
    return CameraModel.looking_at(center, (1.8, 2.25, 0.7), (F, F), (160.0, 100.0), kc, (320, 200))


KC = (-0.2, 0.05, 0.0, 0.0, 0.0)
CAMERAS = {1: _camera((0.15, 0.15, 2.3), KC), 2: _camera((3.45, 0.15, 2.3), KC)}


def _report(node: int, seq: int, t_ms: int) -> ReceivePacket:
    u, v = CAMERAS[node].project(ROBOT[None])[0]
    blocks = (Block(1, round(u), round(v), 16, 16),)
    flags = L.DR_FLAG_PIXY_OK | L.DR_FLAG_SYNCED | L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID
    report = DetectionReport(
        node, seq, 1, 1000, flags, (KeyFrame(t_ms, blocks), KeyFrame(t_ms + 500, blocks))
    )
    return ReceivePacket(NODES[node], 0x1000 + node, 0x01, encode(report))


def test_poses_reach_the_websocket_rest_and_sqlite(tmp_path: Path) -> None:
    db = tmp_path / "gw.sqlite3"
    cams = write_camera_models(tmp_path / "cameras.json", CAMERAS)
    with start_service(tmp_path, cameras=cams, method="rls") as running:
        running.send(_report(1, 1, 0))
        beacons = [
            decode(f.data) for f in running.read_frames(2.5) if isinstance(f, TransmitRequest)
        ]
        assert beacons and isinstance(beacons[-1], SyncBeacon)
        now_ms = beacons[-1].gateway_time_ms
        ws_url = running.base.replace("http", "ws") + "/api/v1/ws"
        with websockets.sync.client.connect(ws_url) as ws:
            k0 = (now_ms // 1000 + 1) * 1000
            running.send(_report(1, 2, k0 + 3))
            running.send(_report(2, 1, k0 + 11))
            poses: list[dict[str, Any]] = []
            end = time.monotonic() + 8
            while time.monotonic() < end and len(poses) < 2:
                with contextlib.suppress(TimeoutError):
                    ev = json.loads(ws.recv(timeout=0.5))
                    if ev["type"] == "pose":
                        poses.append(ev)
        assert len(poses) == 2
        assert {p["index"] for p in poses} == {k0 // 500, k0 // 500 + 1}
        for p in poses:
            assert p["views"] == [1, 2] and p["method"] == "rls" and p["robot"] == 1
            assert np.linalg.norm(np.array(p["position"]) - ROBOT) < 0.02  # whole pixels
        for _ in range(40):  # the store commits every 0.5 s
            got = httpx.get(running.base + "/api/v1/robots/1")
            if got.status_code == 200 and got.json()["index"] == k0 // 500 + 1:
                break
            time.sleep(0.1)
        latest = got.json()
        assert latest["index"] == k0 // 500 + 1 and latest["position"] == poses[-1]["position"]
        now = httpx.get(running.base + "/api/v1/robots/1/now").json()  # the now-cast
        assert now["type"] == "prediction" and now["predicted"] is True and now["robot"] == 1
        assert now["t_measured"] == latest["t"] and now["age_s"] == now["t"] - now["t_measured"]
        assert now["t"] >= latest["t"] and now["run"] == latest["run"]
        assert np.linalg.norm(np.array(now["position"]) - ROBOT) < 0.05  # a robot at rest
        assert httpx.get(running.base + "/api/v1/robots/2/now").status_code == 404
        with websockets.sync.client.connect(ws_url + "?predict_hz=20") as ws:
            # The reports above claim key frames up to 1.5 s ahead of the gateway's clock, so
            # a prediction is first held at the newest pose's time, then runs on with now.
            predicted: list[dict[str, Any]] = []
            while len(predicted) < 200 and (not predicted or predicted[-1]["t"] <= latest["t"]):
                ev = json.loads(ws.recv(timeout=10))
                if ev["type"] == "prediction":  # other events (node updates) may come between
                    predicted.append(ev)
        assert all(p["robot"] == 1 and p["t_measured"] == latest["t"] for p in predicted)
        times = [p["t"] for p in predicted]
        assert times == sorted(times) and times[0] >= latest["t"] and times[-1] > latest["t"]
        assert all(p["age_s"] == p["t"] - p["t_measured"] >= 0.0 for p in predicted)
        with (
            websockets.sync.client.connect(ws_url + "?predict_hz=fast") as ws,
            pytest.raises(websockets.exceptions.ConnectionClosed) as closed,
        ):
            ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
        assert "predict_hz='fast'" in closed.value.rcvd.reason
        health = httpx.get(running.base + "/api/v1/health").json()
        assert health["fusion"]["poses"] == 2 and health["method"] == "rls"
        assert health["service"]["poses"] == 2
    with sqlite3.connect(db) as conn:
        rows = [json.loads(b) for (b,) in conn.execute("SELECT body FROM poses ORDER BY t")]
    assert [r["index"] for r in rows] == [k0 // 500, k0 // 500 + 1]
    assert rows[-1]["position"] == poses[-1]["position"]
