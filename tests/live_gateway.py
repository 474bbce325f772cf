"""A live gateway for tests: the real GatewayService on a serial port (a pty), real HTTP on a
free 127.0.0.1 port, SQLite in the test's folder, its asyncio loop in a thread."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from gateway.config import load_settings
from gateway.geometry.camera import CameraModel
from gateway.service import GatewayService

WAIT_S = 30.0  # a bound on waits for things that take a second or two; never a timed assertion


def write_camera_models(path: Path, cameras: dict[int, CameraModel]) -> Path:
    """CAMERAS.json (docs/cameras.md) of `cameras`, 320 x 200 images, as K, kc, R and t."""
    doc = {
        "format": "wmsn-cameras",
        "version": 1,
        "cameras": [
            {"id": k, "image_size": [320, 200], "K": c.K.tolist(), "kc": list(c.kc),
             "R": c.R.tolist(), "t": c.t.tolist()}
            for k, c in cameras.items()
        ],
    }  # fmt: skip
    path.write_text(json.dumps(doc))
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(cond: Any, what: str) -> Any:
    """cond()'s first truthy value; fails after WAIT_S."""
    end = time.monotonic() + WAIT_S
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.1)


def get_json(url: str, token: str | None = None) -> Any:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        r = httpx.get(url, timeout=2.0, headers=headers)
    except httpx.TransportError:
        return None
    return r.json() if r.status_code == 200 else None


@contextlib.contextmanager
def live_service(port: str, tmp_path: Path, **options: Any) -> Iterator[tuple[GatewayService, str]]:
    """GatewayService on serial `port`, HTTP on a free port; yields (service, base URL)."""
    settings = load_settings(
        None,
        **{
            "serial.port": port,
            "http.port": free_port(),
            "database": tmp_path / "gw.sqlite3",
            **options,
        },
    )
    service = GatewayService(settings, port=port)
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    thread = threading.Thread(target=loop.run_until_complete, args=(service.run(stop),))
    thread.start()
    base = f"http://127.0.0.1:{settings.http.port}"
    try:
        token = settings.http.token
        wait_for(lambda: get_json(base + "/api/v1/health", token) is not None, "the HTTP server")
        yield service, base
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(timeout=15)
        loop.close()
    assert not thread.is_alive(), "the service did not stop"
