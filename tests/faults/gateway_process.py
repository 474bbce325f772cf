"""The real gateway as a process (`python -m gateway run`) on a pty the test plays coordinator on.

`Coordinator` owns the pty master: it writes real API frames (two camera nodes seeing one robot
through CAMERAS.json written here) and reads what the gateway sends (beacons). `Gateway` starts
and stops (or `kill -9`s) the process; results are read over real HTTP and WebSocket on
127.0.0.1 and from the real SQLite file.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from live_gateway import free_port, wait_for, write_camera_models

from gateway.geometry.camera import CameraModel
from protocol import layout as L
from protocol.messages import Block, DetectionReport, KeyFrame, SyncBeacon, decode, encode
from protocol.xbee import FrameDecoder, ReceivePacket, TransmitRequest, encode_frame

NODES = {1: 0x0013A20040000001, 2: 0x0013A20040000002}
ROBOT = np.array([1.6, 2.0, 0.75])
_F = 160.0 / np.tan(np.radians(30.0))
CAMERAS = {
    k: CameraModel.looking_at(c, (1.8, 2.25, 0.7), (_F, _F), (160.0, 100.0), (0.0,) * 5, (320, 200))
    for k, c in {1: (0.15, 0.15, 2.3), 2: (3.45, 0.15, 2.3)}.items()
}


def write_cameras(path: Path) -> Path:
    return write_camera_models(path, CAMERAS)


def report(node: int, seq: int, t_ms: int, beacon_seq: int = 1) -> ReceivePacket:
    """A DetectionReport of the robot seen by `node` at t_ms and t_ms + 500 (gateway ms)."""
    u, v = CAMERAS[node].project(ROBOT[None])[0]
    blocks = (Block(1, round(u), round(v), 16, 16),)
    flags = L.DR_FLAG_PIXY_OK | L.DR_FLAG_SYNCED | L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID
    rep = DetectionReport(
        node, seq, beacon_seq, 1000, flags, (KeyFrame(t_ms, blocks), KeyFrame(t_ms + 500, blocks))
    )
    return ReceivePacket(NODES[node], 0x1000 + node, 0x01, encode(rep))


class Coordinator:
    """The pty master: the test's side of the serial line."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)
        os.set_blocking(self.master, False)
        self.decoder = FrameDecoder(api_mode=2)
        self.seq = {n: 0 for n in NODES}

    def send(self, frame: ReceivePacket) -> None:
        os.write(self.master, encode_frame(frame, api_mode=2))

    def send_reports(self, t_ms: int, beacon_seq: int = 1) -> None:
        """Both nodes report key frames at t_ms and t_ms + 500: two poses once fused."""
        for node in NODES:
            self.seq[node] += 1
            self.send(report(node, self.seq[node], t_ms + 3 * node, beacon_seq))

    def frames(self) -> list[object]:
        out: list[object] = []
        while True:
            try:
                data = os.read(self.master, 4096)
            except BlockingIOError:
                return out
            out.extend(self.decoder.feed(data))

    def gateway_ms(self, at_least: int = 0) -> int:
        """Gateway time (ms) of the newest beacon at or after `at_least`, waiting for one."""

        def newest() -> int | None:
            times = [
                b.gateway_time_ms
                for f in self.frames()
                if isinstance(f, TransmitRequest)
                and isinstance(b := decode(f.data), SyncBeacon)
                and b.gateway_time_ms >= at_least
            ]
            if not times:
                time.sleep(0.1)
            return max(times) if times else None

        return int(wait_for(newest, f"a beacon at gateway time >= {at_least} ms"))

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


class Gateway:
    """`python -m gateway run` on the coordinator's pty: coarse sync, 1 s beacons."""

    def __init__(self, coordinator: Coordinator, tmp_path: Path, **env: str) -> None:
        self.coordinator = coordinator
        self.db = tmp_path / "gw.sqlite3"
        self.cameras = write_cameras(tmp_path / "cameras.json")
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}/api/v1"
        self.env = {**os.environ, "WMSN_SYNC__PERIOD_S": "1.0", **env}
        self.args: list[str] = []
        self.proc: subprocess.Popen[str] | None = None
        self.log = tmp_path / "gateway.log"

    def start(self, *args: str) -> Gateway:
        cmd = [sys.executable, "-m", "gateway", "run", "--serial", self.coordinator.path]
        cmd += ["--sync", "coarse", "--cameras", str(self.cameras), "--db", str(self.db)]
        cmd += ["--port", str(self.port), *args]
        with self.log.open("a") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=log, text=True, env=self.env)
        try:
            wait_for(
                lambda: self._alive() and self.get("/health") is not None, "the gateway's HTTP"
            )
        except BaseException:
            # a gateway left running would keep reopening its port's path, and take the next
            # pty that gets the same /dev/pts number from a later test
            self.proc.kill()
            self.proc.wait(timeout=10)
            raise
        return self

    def _alive(self) -> bool:
        assert self.proc is not None
        if self.proc.poll() is not None:
            raise AssertionError(f"the gateway exited {self.proc.returncode}: {self.log_text()}")
        return True

    def log_text(self) -> str:
        return self.log.read_text()[-3000:]

    def get(self, path: str, timeout: float = 5.0) -> Any:
        """The JSON of a 200 answer, None for any other status or no answer."""
        try:
            r = httpx.get(self.base + path, timeout=timeout)
        except httpx.TransportError:
            return None
        return r.json() if r.status_code == 200 else None

    def status(self, path: str) -> int:
        return httpx.get(self.base + path, timeout=5.0).status_code

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> int:
        """SIGTERM, as systemd stops it; the exit code."""
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            return self.proc.wait(timeout=20)
        self.proc.kill()
        return self.proc.wait(timeout=10)


@contextlib.contextmanager
def tmpfs(where: Path, size: str, *, read_only: bool = False) -> Iterator[Path]:
    """A real tmpfs of `size` mounted at `where`, read-only if asked (needs root: the test
    skips otherwise); unmounted on exit."""
    where.mkdir()
    options = f"ro,size={size}" if read_only else f"size={size}"
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)
