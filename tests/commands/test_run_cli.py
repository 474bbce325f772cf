"""`wmsn-gateway run`: clear errors for bad input, and a clean stop on SIGTERM (systemd's way)."""

from __future__ import annotations

import contextlib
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


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "gateway", "run", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (None, "cannot read: No such file or directory"),
        ('{"cameras": 3}', "cameras: expected a list, got int"),
        ("{not json", "badcam.json"),
    ],
)
def test_a_bad_cameras_file_is_one_sentence(
    tmp_path: Path, content: str | None, expected: str
) -> None:
    path = tmp_path / "badcam.json"
    if content is not None:
        path.write_text(content)
    done = _run("--serial", "/dev/null", "--cameras", str(path), "--db", str(tmp_path / "d.db"))
    assert done.returncode == 2
    assert expected in done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_a_missing_serial_port_lists_the_ports_that_exist(tmp_path: Path) -> None:
    done = _run("--serial", "/dev/ttyUSB97", "--db", str(tmp_path / "d.db"))
    assert done.returncode == 2
    assert "serial port /dev/ttyUSB97 does not exist (ports present:" in done.stderr


def test_run_on_the_emulator_serves_nodes_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    port = free_port()
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", "emulator", "--port", str(port)]
    cmd += ["--db", str(tmp_path / "gw.sqlite3")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        nodes: list[dict[str, object]] = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(nodes) < 4:
            with contextlib.suppress(httpx.TransportError):
                nodes = httpx.get(f"http://127.0.0.1:{port}/api/v1/nodes", timeout=1).json()
            time.sleep(0.2)
        assert sorted(n["node"] for n in nodes) == [1, 2, 3, 4]  # type: ignore[type-var]
        health = httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=1).json()
        assert health["serial"]["connected"] is True
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "Traceback" not in err


def test_an_http_port_in_use_is_one_clear_error_and_the_emulator_stops(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = _run("--serial", "emulator", "--port", str(port), "--db", str(tmp_path / "d.db"))
    assert done.returncode == 2
    assert f"nothing could listen on 127.0.0.1:{port}" in done.stderr
    assert "Traceback" not in done.stderr


def test_the_emulator_does_not_outlive_a_killed_gateway(tmp_path: Path) -> None:
    port = free_port()
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", "emulator", "--port", str(port)]
    cmd += ["--db", str(tmp_path / "gw.sqlite3")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: list[int] = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not children:
            with contextlib.suppress(httpx.TransportError):
                httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=1)
                text = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text()
                children = [int(c) for c in text.split()]
            time.sleep(0.2)
        assert children, "the gateway started no emulator"
    finally:
        proc.kill()  # SIGKILL: no cleanup runs in the gateway
        proc.wait(timeout=10)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_running(c) for c in children):
        time.sleep(0.1)
    assert not any(_running(c) for c in children)


def _running(pid: int) -> bool:
    """Alive and not a zombie (whoever adopted it may not have reaped it yet)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"
