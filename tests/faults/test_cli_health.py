"""Health tells the truth about a silent port, and the systemd watchdog is fed by the data
path's progress, not by the reader thread being alive.

- The real gateway process on a pty the test plays coordinator on: after its reports the
  coordinator goes quiet (answers nothing, as a hung or unplugged-but-open radio would), and
  health goes "degraded" with the reason; a frame brings it back to "ok".
- The real GatewayService on a pty with a real notify socket (the test plays systemd): while
  frames keep coming but none gets through the pipeline (every chunk's processing fails),
  WATCHDOG=1 stops; once they get through again it comes back.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from gateway_process import Coordinator, Gateway
from live_gateway import live_service, wait_for

PERIOD_S = 1.0  # the Gateway helper's beacon period: silence after 3 of them is "degraded"


def test_a_silent_open_port_reads_degraded_with_the_reason(
    coordinator: Coordinator, tmp_path: Path
) -> None:
    gw = Gateway(coordinator, tmp_path)
    try:
        gw.start()
        coordinator.send_reports(0)
        t = coordinator.gateway_ms()
        coordinator.send_reports(t)
        wait_for(lambda: gw.get("/health")["status"] == "ok", "health ok while frames come")
        health = wait_for(
            lambda: (h := gw.get("/health"))["status"] == "degraded" and h,
            "health to go degraded on a silent port",
        )
        assert health["serial"]["connected"] is True
        assert "no frame since the last one from the coordinator" in health["reason"]
        assert "while the port is open (more than 3 s)" in health["reason"]
        coordinator.send_reports(coordinator.gateway_ms())
        health = wait_for(lambda: (h := gw.get("/health"))["status"] == "ok" and h, "ok again")
        assert health["reason"] is None
    finally:
        assert gw.stop() == 0, gw.log_text()


class Systemd:
    """The notify socket: every datagram the service sends, in a list, read on demand."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setblocking(False)

    def drain(self) -> list[str]:
        got = []
        with contextlib.suppress(BlockingIOError):
            while True:
                got.append(self.sock.recv(256).decode())
        return got


@pytest.fixture
def systemd(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Systemd]:
    path = tmp_path / "notify.sock"
    s = Systemd(path)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    try:
        yield s
    finally:
        s.sock.close()


def _pings_while_frames_come(coordinator: Coordinator, systemd: Systemd, rounds: int) -> int:
    """WATCHDOG=1 datagrams while the coordinator sends a report every 0.1 s for `rounds`
    service flush periods (0.5 s each)."""
    systemd.drain()
    t = coordinator.gateway_ms()
    for _ in range(rounds * 5):
        t += 100
        coordinator.send_reports(t)
        time.sleep(0.1)
    return systemd.drain().count("WATCHDOG=1")


def test_the_watchdog_is_fed_by_pipeline_progress(
    coordinator: Coordinator, tmp_path: Path, systemd: Systemd
) -> None:
    with live_service(coordinator.path, tmp_path, **{"sync.period_s": PERIOD_S}) as (service, _):
        coordinator.send_reports(0)
        assert _pings_while_frames_come(coordinator, systemd, 4) > 0

        processed = service.counters["chunks"]

        def stuck(rx_ns: int, data: bytes) -> None:
            raise RuntimeError("the pipeline is stuck")  # every chunk's processing fails

        service._process_chunk = stuck  # type: ignore[method-assign]
        try:
            # the first check after the switch may still see chunks processed before it
            _pings_while_frames_come(coordinator, systemd, 3)
            assert _pings_while_frames_come(coordinator, systemd, 6) == 0
            assert service.counters["chunks"] == processed  # nothing got through
            assert os.environ["NOTIFY_SOCKET"]
        finally:
            del service._process_chunk  # the real one again
        wait_for(lambda: _pings_while_frames_come(coordinator, systemd, 2) > 0, "pings again")
