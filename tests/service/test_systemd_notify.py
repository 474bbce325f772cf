"""The service speaks systemd's notify protocol (deploy/wmsn-gateway.service is Type=notify with
WatchdogSec): READY=1 once the port and HTTP server are up, WATCHDOG=1 while the serial reader
lives, STOPPING=1 on SIGTERM. The test plays systemd: a real AF_UNIX datagram socket."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from live_gateway import free_port

pytestmark = pytest.mark.slow  # an end-to-end run of real processes


def test_ready_watchdog_and_stopping_reach_the_notify_socket(tmp_path: Path) -> None:
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(0.5)
    port = free_port()
    env = {**os.environ, "NOTIFY_SOCKET": str(sock_path)}
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", "emulator", "--port", str(port)]
    cmd += ["--db", str(tmp_path / "gw.sqlite3")]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got: list[str] = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not ("READY=1" in got and "WATCHDOG=1" in got):
            with contextlib.suppress(TimeoutError):
                got.append(sock.recv(256).decode())
        assert "READY=1" in got and "WATCHDOG=1" in got, got
        # READY means what it says: the HTTP server answers
        assert httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=2).status_code == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    while True:
        try:
            got.append(sock.recv(256).decode())
        except (TimeoutError, BlockingIOError):
            break
    sock.close()
    assert proc.returncode == 0, err
    assert got.index("READY=1") < got.index("WATCHDOG=1")
    assert got[-1] == "STOPPING=1"


def test_an_api_open_beyond_this_machine_without_a_token_is_warned_about() -> None:
    from gateway.service import exposure_warning

    for host in ("0.0.0.0", "192.0.2.7", "::", "gateway.local"):
        warning = exposure_warning(host, None)
        assert warning is not None and host in warning and "http.token" in warning
    for host, token in (("127.0.0.1", None), ("::1", None), ("localhost", None), ("0.0.0.0", "s")):
        assert exposure_warning(host, token) is None
