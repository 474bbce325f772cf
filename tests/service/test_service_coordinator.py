"""At start the gateway asks its coordinator who it is (0x08 AT queries, 0x88 answers) and says in
/api/v1/health, and in its log, when the radio's settings do not match its own."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from live_gateway import free_port

from gateway.emulator.engine import COORDINATOR64
from gateway.emulator.process import EmulatorProcess

pytestmark = pytest.mark.slow  # an end-to-end run of real processes


def _coordinator_state(tmp_path: Path, emu_api_mode: int, emu_baud: int) -> tuple[Any, str]:
    emu = EmulatorProcess("paper-room1", 0, emu_api_mode, emu_baud, "fine")
    port = free_port()
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", emu.path, "--port", str(port)]
    cmd += ["--db", str(tmp_path / "gw.sqlite3"), "--log-level", "INFO"]
    gw = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    state: Any = None
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=1).json()
                state = health["coordinator"]
                if state["answered"] and state["firmware"] is not None:
                    break
                if state["status"] == "not answering":
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
    finally:
        gw.send_signal(signal.SIGTERM)
        _, err = gw.communicate(timeout=20)
        emu.close()
    assert gw.returncode == 0, err
    return state, err


def test_the_gateway_knows_its_coordinator_and_finds_nothing_wrong(tmp_path: Path) -> None:
    state, log = _coordinator_state(tmp_path, 2, 115200)
    assert state["address64"] == f"{COORDINATOR64:016X}"
    assert (state["api_mode"], state["baud"], state["warnings"]) == (2, 115200, [])
    assert state["channel"] is not None and state["pan_id"] is not None
    assert f"coordinator {COORDINATOR64:016X}" in log


@pytest.mark.parametrize(
    ("api_mode", "baud", "warning"),
    [
        (1, 115200, "runs API mode AP=1 but the gateway is configured for AP=2"),
        # a 9600-baud radio read at 115200 is garbage (the emulator's pty resamples the bytes as
        # a UART would), so the gateway can only say that nothing answers and why that may be
        (2, 9600, "bytes arrived but none formed an answer, the mark of a wrong baud rate"),
    ],
)
def test_a_coordinator_set_up_differently_is_named_in_health_and_log(
    tmp_path: Path, api_mode: int, baud: int, warning: str
) -> None:
    state, log = _coordinator_state(tmp_path, api_mode, baud)
    assert any(warning in w for w in state["warnings"]), state
    assert warning in log
