"""`emulate --fast`: a capture of N simulated seconds, as fast as the machine can run it.

The stand-in gateway (beacons.py) reads the port's output and writes beacons; both directions
go to the capture with simulated times (monotonic = simulated ns, wall = WALL_EPOCH_NS + the
same), rx records one per output frame stamped when its last byte left the UART, tx records
one per frame written.
"""

from __future__ import annotations

import json
from typing import IO, Any

from gateway.emulator.beacons import BeaconSender
from gateway.emulator.engine import Emulator
from gateway.emulator.scenarios import ScenarioParams
from gateway.io.capture import CaptureWriter

WALL_EPOCH_NS = 1_700_000_000_000_000_000  # 2023-11-14T22:13:20Z, a fixed epoch for fast captures
STEP_US = 50_000


def run_fast(
    params: ScenarioParams,
    seed: int,
    duration_s: float,
    *,
    api_mode: int = 2,
    baud: int = 115200,
    capture: CaptureWriter | None = None,
    truth: IO[str] | None = None,
) -> Emulator:
    def sink(rec: dict[str, Any]) -> None:
        assert truth is not None
        truth.write(json.dumps(rec, separators=(",", ":")) + "\n")

    emu = Emulator(params, seed=seed, api_mode=api_mode, baud=baud, truth=sink if truth else False)
    sender = BeaconSender(params, api_mode, baud) if params.beacons else None
    end = int(duration_s * 1e6)
    t = 0
    while t < end:
        nxt = min(end, t + STEP_US)
        if sender is not None:
            nxt = min(nxt, max(sender.next_round_us, t + 1))
        for tc, data in emu.advance_chunks(nxt):
            if capture is not None:
                capture.write("rx", data, tc * 1000, WALL_EPOCH_NS + tc * 1000)
            if sender is not None:
                sender.observe(data)
        if sender is not None and nxt >= sender.next_round_us:
            for wire in sender.round(nxt):
                if capture is not None:
                    capture.write("tx", wire, nxt * 1000, WALL_EPOCH_NS + nxt * 1000)
                emu.write(wire, nxt)
        t = nxt
    return emu
