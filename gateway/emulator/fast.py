"""`emulate --fast`: a capture of N simulated seconds, as fast as the machine can run it.

The stand-in gateway (beacons.py) reads the port's output and writes beacons; both directions
go to the capture with simulated times (monotonic = simulated ns, wall = WALL_EPOCH_NS + the
same), rx records one per output frame stamped when its last byte left the UART, tx records
one per frame written.
"""

from __future__ import annotations

import json
from collections import deque
from typing import Any, Literal, Protocol

from gateway.emulator.beacons import BeaconSender
from gateway.emulator.engine import Emulator, FirmwareSpec
from gateway.emulator.scenarios import ScenarioParams


class TextSink(Protocol):
    def write(self, text: str, /) -> int: ...


class RecordSink(Protocol):
    """What run_fast needs of a capture: CaptureWriter.write."""

    def write(
        self,
        direction: Literal["rx", "tx"],
        data: bytes,
        mono_ns: int | None = None,
        wall_ns: int | None = None,
    ) -> None: ...


WALL_EPOCH_NS = 1_700_000_000_000_000_000  # 2023-11-14T22:13:20Z, a fixed epoch for fast captures
STEP_US = 50_000


def run_fast(
    params: ScenarioParams,
    seed: int,
    duration_s: float,
    *,
    api_mode: int = 2,
    baud: int = 115200,
    ao: int = 0,
    capture: RecordSink | None = None,
    truth: TextSink | None = None,
    firmware: FirmwareSpec | None = None,
) -> Emulator:
    """Run and return the emulator; with `firmware`, its simulators are stopped at the end
    (the returned emulator still holds the run's state and counters)."""

    def sink(rec: dict[str, Any]) -> None:
        assert truth is not None
        truth.write(json.dumps(rec, separators=(",", ":")) + "\n")

    emu = Emulator(
        params,
        seed=seed,
        api_mode=api_mode,
        baud=baud,
        ao=ao,
        truth=sink if truth else False,
        firmware=firmware,
    )
    try:
        _run(emu, params, api_mode, baud, duration_s, capture)
    finally:
        emu.close()
    return emu


def _run(
    emu: Emulator,
    params: ScenarioParams,
    api_mode: int,
    baud: int,
    duration_s: float,
    capture: RecordSink | None,
) -> None:
    sender = BeaconSender(params, api_mode, baud) if params.beacons else None
    end = int(duration_s * 1e6)
    writes: deque[tuple[int, bytes]] = deque()
    t = 0
    while t < end:
        nxt = min(end, t + STEP_US)
        if sender is not None:
            nxt = min(nxt, max(sender.next_round_us, t + 1))
        if writes:
            nxt = min(nxt, max(writes[0][0], t + 1))
        for tc, data in emu.advance_chunks(nxt):
            if capture is not None:
                capture.write("rx", data, tc * 1000, WALL_EPOCH_NS + tc * 1000)
            if sender is not None:
                sender.observe(data)
        if sender is not None and nxt >= sender.next_round_us:
            writes.extend(sender.round(nxt))
        while writes and writes[0][0] <= nxt:
            tw, wire = writes.popleft()
            if capture is not None:
                capture.write("tx", wire, tw * 1000, WALL_EPOCH_NS + tw * 1000)
            emu.write(wire, tw)
        t = nxt
