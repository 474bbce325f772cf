"""Shared runs of the emulator for tests/emulator: one live session on a real pty, one fast capture.

The fixtures are registered by conftest.py; tests import constants and types from here (a
uniquely named module, since `conftest` is ambiguous across test folders).

The live session runs `run_pty` (the code behind `wmsn-gateway emulate`) in a thread on a real
pseudo-terminal; the test's own thread is the gateway: it opens the pty with pyserial, asks the
coordinator AT questions, sends ND once every node has joined, and plays the paper's sync
beacons with the stand-in gateway's BeaconSender (protocol only). Everything the emulator was
given (time, bytes) is recorded by a thin subclass, so other tests can rebuild the same run.
"""

from __future__ import annotations

import io
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import serial

from gateway.emulator.beacons import BeaconSender
from gateway.emulator.engine import Emulator
from gateway.emulator.fast import run_fast
from gateway.emulator.pty import PtyLink, run_pty
from gateway.emulator.scenarios import ScenarioParams, scenario
from gateway.io.capture import CaptureWriter
from protocol import xbee as X

SEED = 7
LIVE_S = 4.5  # real seconds of the live session: beacons at 1.5 s, ND at 2.2 s
ND_AT_S = 2.2  # every node of paper-room1 has joined by 1.6 s (boot <= 1.0 s, join <= 0.6 s)
AT_QUERIES = (
    b"AP",
    b"AO",
    b"BD",
    b"SH",
    b"SL",
    b"MY",
    b"NP",
    b"VR",
    b"HV",
    b"ID",
    b"CH",
    b"NT",
    b"NO",
    b"AI",
    b"OP",
)
ND_FRAME_ID = 0x40
FAST_S = 30.0


class RecordingEmulator(Emulator):
    """An Emulator that remembers every (time, bytes) it was written."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.inbound: list[tuple[int, bytes]] = []

    def write(self, data: bytes, at_us: int | None = None) -> None:
        self.inbound.append((self.now_us if at_us is None else at_us, bytes(data)))
        super().write(data, at_us)


class HeldLink(PtyLink):
    """A pty pair that stays open after run_pty returns, so the test can drain it."""

    def close(self) -> None:
        pass

    def really_close(self) -> None:
        super().close()


@dataclass
class LiveSession:
    params: ScenarioParams
    emu: RecordingEmulator
    received: bytes  # every byte pyserial read from the pty
    sent: list[bytes] = field(default_factory=list)  # every frame the test wrote
    path: str = ""

    def frames(self) -> list[X.Frame]:
        return list(X.FrameDecoder(2).feed(self.received))


def _drain(port: serial.Serial, sink: bytearray, sender: BeaconSender | None) -> None:
    data = port.read(4096)
    if data:
        sink += data
        if sender is not None:
            sender.observe(data)


@pytest.fixture(scope="session")
def live() -> Iterator[LiveSession]:
    params = scenario("paper-room1")
    emu = RecordingEmulator(params, seed=SEED, api_mode=2, baud=115200, truth=True)
    link = HeldLink()
    port = serial.Serial(link.path, 115200, timeout=0.02)  # open before any byte is written
    runner = threading.Thread(
        target=run_pty, args=(emu, LIVE_S), kwargs={"out": io.StringIO(), "link": link}
    )
    sender = BeaconSender(params, 2, 115200)
    got = bytearray()
    sent: list[bytes] = []

    def send(frame: X.Frame) -> None:
        wire = X.encode_frame(frame, 2)
        sent.append(wire)
        port.write(wire)

    runner.start()
    t0 = time.monotonic()
    for k, cmd in enumerate(AT_QUERIES, start=1):
        send(X.AtCommand(k, cmd))
    nd_sent = False
    while runner.is_alive():
        _drain(port, got, sender)
        now_us = int((time.monotonic() - t0) * 1e6)
        if not nd_sent and now_us >= ND_AT_S * 1e6:
            send(X.AtCommand(ND_FRAME_ID, b"ND"))
            nd_sent = True
        if now_us >= sender.next_round_us:
            for _, wire in sender.round(now_us):
                sent.append(wire)
                port.write(wire)
    runner.join()
    _drain(port, got, None)  # what run_pty wrote before it returned
    _drain(port, got, None)
    port.close()
    link.really_close()
    yield LiveSession(params, emu, bytes(got), sent, link.path)


@dataclass
class FastRun:
    params: ScenarioParams
    path: Path
    truth: list[dict[str, Any]]


class TextLines:
    """A text sink (run_fast's truth=) that keeps the lines."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def write(self, text: str, /) -> int:
        self.lines.append(text)
        return len(text)


@pytest.fixture(scope="session")
def fast_capture(tmp_path_factory: pytest.TempPathFactory) -> FastRun:
    """`emulate --fast` of paper-room1, seed SEED, FAST_S simulated seconds (in-process)."""
    import json

    params = scenario("paper-room1")
    path = tmp_path_factory.mktemp("fast") / "room1.wcap"
    truth = TextLines()
    meta = {"source": "emulator", "scenario": params.name, "seed": SEED, "api_mode": 2}
    with CaptureWriter(path, meta) as cap:
        run_fast(params, SEED, FAST_S, capture=cap, truth=truth)
    return FastRun(params, path, [json.loads(line) for line in truth.lines])
