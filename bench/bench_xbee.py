"""Frames per second of protocol.xbee.FrameDecoder against digi-xbee's reader path.

The stream: N 0x90 Receive Packets, each carrying a 72-byte payload of random bytes (the size
of a DetectionReport), in AP=2 (escaped), built by our encoder from a fixed seed.

- ours: ``FrameDecoder(api_mode=2).feed`` over the stream in 4096-byte chunks.
- digi-xbee 1.5.0: ``XBeeSerialPort.wait_for_frame(OperatingMode.ESCAPED_API_MODE)`` (which reads
  byte by byte and returns the unescaped frame) followed by ``build_frame`` on each frame, the
  path its reader thread takes. The port is an ``XBeeSerialPort`` whose ``read`` serves the same
  bytes from memory, so no serial I/O is timed (that only flatters digi-xbee).

Both run in this process on the same bytes; each side is timed best-of-R. Prints both rates and
the ratio. Usage: ``python bench/bench_xbee.py [N] [R]``.
"""

from __future__ import annotations

import io
import random
import sys
import time

from digi.xbee.models.mode import OperatingMode
from digi.xbee.packets.factory import build_frame
from digi.xbee.serial import XBeeSerialPort

from protocol.xbee import FrameDecoder, ReceivePacket, encode_frame

CHUNK = 4096
PAYLOAD = 72


class MemorySerialPort(XBeeSerialPort):  # type: ignore[misc]
    """digi-xbee's serial port class, reading from a bytes buffer instead of a device."""

    def __init__(self, data: bytes) -> None:
        super().__init__(9600, None)
        self._source = io.BytesIO(data)

    def read(self, size: int = 1) -> bytes:
        return self._source.read(size)


def make_stream(n: int, seed: int = 2) -> bytes:
    rng = random.Random(seed)
    frames = []
    for _ in range(n):
        frame = ReceivePacket(
            src64=0x0013A20040000000 | rng.getrandbits(24),
            src16=rng.getrandbits(16),
            options=0x01,
            data=rng.randbytes(PAYLOAD),
        )
        frames.append(encode_frame(frame, api_mode=2))
    return b"".join(frames)


def run_ours(stream: bytes) -> int:
    decoder = FrameDecoder(api_mode=2)
    count = 0
    for i in range(0, len(stream), CHUNK):
        count += len(decoder.feed(stream[i : i + CHUNK]))
    return count


def run_digi(stream: bytes) -> int:
    port = MemorySerialPort(stream)
    count = 0
    while True:
        raw = port.wait_for_frame(OperatingMode.ESCAPED_API_MODE)
        if raw is None:
            return count
        build_frame(raw, OperatingMode.API_MODE)
        count += 1


def best_rates(stream: bytes, n: int, repeats: int) -> tuple[float, float]:
    """Best-of-``repeats`` frames/s of (digi-xbee, ours), the two alternating so that a
    neighbour's load on the machine hits both alike."""
    best = {run_digi: float("inf"), run_ours: float("inf")}
    for _ in range(repeats):
        for fn in best:
            t0 = time.perf_counter()
            got = fn(stream)
            elapsed = time.perf_counter() - t0
            if got != n:
                raise SystemExit(f"{fn.__name__} decoded {got} frames, expected {n}")
            best[fn] = min(best[fn], elapsed)
    return n / best[run_digi], n / best[run_ours]


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    stream = make_stream(n)
    digi, ours = best_rates(stream, n, repeats)
    print(f"stream: {n} frames of 0x90 with {PAYLOAD}-byte payloads, AP=2, {len(stream)} bytes")
    print(f"digi-xbee wait_for_frame + build_frame: {digi:12,.0f} frames/s")
    print(f"FrameDecoder.feed ({CHUNK}-byte chunks):  {ours:12,.0f} frames/s")
    print(f"ratio: {ours / digi:.1f}x")


if __name__ == "__main__":
    main()
