"""Shared runs of the emulator for tests/emulator: one live session on a real pty, one fast capture.

The fixtures are registered by conftest.py; tests import constants and types from here (a
uniquely named module, since `conftest` is ambiguous across test folders).

The live session runs `run_pty` (the code behind `wmsn-gateway emulate`) in a thread on a real
pseudo-terminal; the test's own thread is the gateway: it opens the pty with pyserial, asks the
coordinator AT questions, sends ND once every node has joined (its 0x95 came), and plays the paper's sync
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
from protocol import layout as L
from protocol import messages as M
from protocol import xbee as X

SEED = 7
LIVE_MAX_S = 60.0  # a safety stop only: the session ends when it has what the tests need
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
MIN_CHECKED_BLOCKS = 10  # blocks the pty test compares with the truth (any report, synced or not)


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


class _Progress:
    """What the session has seen so far, to know when every check has its material."""

    def __init__(self, nodes: int) -> None:
        self.nodes = nodes
        self.decoder = X.FrameDecoder(2)
        self.joined: set[int] = set()
        self.answers: dict[int, int] = {}
        self.statuses: set[int] = set()
        self.synced_blocks = 0
        self.blocks = 0

    def feed(self, data: bytes) -> None:
        for f in self.decoder.feed(data):
            if isinstance(f, X.NodeIdentification):
                self.joined.add(f.src64)
            elif isinstance(f, X.AtCommandResponse):
                self.answers[f.frame_id] = self.answers.get(f.frame_id, 0) + 1
            elif isinstance(f, X.TransmitStatus):
                self.statuses.add(f.frame_id)
            elif isinstance(f, X.ReceivePacket):
                m = M.decode(f.data)
                if isinstance(m, M.DetectionReport):
                    n = sum(len(kf.blocks) for kf in m.valid_key_frames)
                    self.blocks += n
                    if m.flags & L.DR_FLAG_SYNCED:
                        self.synced_blocks += n

    def complete(self, tx_ids: list[int]) -> bool:
        return (
            all(k in self.answers for k in range(1, len(AT_QUERIES) + 1))
            and self.answers.get(ND_FRAME_ID, 0) >= self.nodes
            and bool(tx_ids)
            and all(i in self.statuses for i in tx_ids)
            and self.synced_blocks >= 3
            and self.blocks >= MIN_CHECKED_BLOCKS
        )


@pytest.fixture(scope="session")
def live() -> Iterator[LiveSession]:
    """The live session; it ends once every check has its material (at most LIVE_MAX_S)."""
    params = scenario("paper-room1")
    emu = RecordingEmulator(params, seed=SEED, api_mode=2, baud=115200, truth=True)
    link = HeldLink()
    port = serial.Serial(link.path, 115200, timeout=0.02)  # open before any byte is written
    stop = threading.Event()
    runner = threading.Thread(
        target=run_pty,
        args=(emu, LIVE_MAX_S),
        kwargs={"out": io.StringIO(), "link": link, "stop_event": stop},
    )
    sender = BeaconSender(params, 2, 115200)
    progress = _Progress(len(emu.nodes))
    got = bytearray()
    sent: list[bytes] = []
    tx_ids: list[int] = []

    def send(wire: bytes) -> None:
        sent.append(wire)
        tx_ids.extend(
            f.frame_id for f in X.FrameDecoder(2).feed(wire) if isinstance(f, X.TransmitRequest)
        )
        port.write(wire)

    def drain() -> None:
        data = port.read(4096)
        if data:
            got.extend(data)
            sender.observe(data)
            progress.feed(data)

    runner.start()
    t0 = time.monotonic()
    for k, cmd in enumerate(AT_QUERIES, start=1):
        send(X.encode_frame(X.AtCommand(k, cmd), 2))
    nd_sent = False
    while runner.is_alive():
        drain()
        if not nd_sent and len(progress.joined) == len(emu.nodes):
            send(X.encode_frame(X.AtCommand(ND_FRAME_ID, b"ND"), 2))
            nd_sent = True
        now_us = int((time.monotonic() - t0) * 1e6)
        if now_us >= sender.next_round_us:
            for _, wire in sender.round(now_us):
                send(wire)
        if progress.complete(tx_ids):
            stop.set()
    runner.join()
    drain()  # what run_pty wrote before it returned
    drain()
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
