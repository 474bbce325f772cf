"""A camera node run as the real firmware: one simavr harness process per node.

`FirmwareNode` starts `firmware/arduino/build-sim/harness` (built on first use with
`make -C firmware/arduino harness`, which needs libsimavr-dev and libelf-dev) on the ELF the
Makefile builds (`build-uno/wmsn_node.elf`) and talks to it over a pipe. The harness runs the
ATmega328P at 16 MHz, plays the XBee on the UART and the PIXY on SPI
(firmware/arduino/sim/harness.c). Simulated time only moves when you call `advance_to`; all
times are integer microseconds of simulated (true) time since the node's reset.

    node = FirmwareNode(elf, node_id=3, rate_ppm=1500.0)
    node.set_pixy_frame(0, [Block(1, 160, 100, 20, 30)])      # what the camera sees from t=0
    node.deliver(1_000_000, xbee_bytes)                       # UART bytes the XBee passes on
    for t_us, data in node.advance_to(2_000_000):             # bytes the node transmitted
        ...
    node.close()

- `deliver(t_us, data)`: bytes reach the node's UART from `t_us` on, one after another at the
  UART's baud (what the node's XBee would pass to the Arduino: 0x90 frames, 0x8B statuses,
  0x8A modem statuses, AP=2). Calls must come in non-decreasing `t_us`.
- `set_pixy_frame(t_us, blocks)`: from `t_us` on, every PIXY frame (one per 20 ms, on the
  node's own clock) holds these blocks; an empty list means the camera sees nothing.
  Non-decreasing `t_us` as well.
- `advance_to(t_us)`: runs the firmware until `t_us` and returns what it transmitted since
  the last call, as `(t_us, bytes)` runs of consecutive bytes (each run stamped with the
  time of its first byte).
- `rate_ppm`: the node's resonator error; its `millis()` runs fast by that much against
  simulated time, as a real UNO's does against the gateway.

The PIXY bytes come from `pixy_frame_bytes` (CMUcam5 SPI stream, words MSB first).
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import TracebackType

from protocol import pixy
from protocol.messages import Block

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "firmware" / "arduino"
DEFAULT_ELF = FIRMWARE_DIR / "build-uno" / "wmsn_node.elf"
HARNESS = FIRMWARE_DIR / "build-sim" / "harness"


class FirmwareError(RuntimeError):
    """The harness failed to start, rejected a command or the simulated CPU stopped."""


def build_harness() -> Path:
    """Build the simavr harness if it is missing; returns its path."""
    if not HARNESS.exists():
        if shutil.which("make") is None:
            raise FirmwareError("make is needed to build the simavr harness")
        subprocess.run(
            ["make", "-s", "-C", str(FIRMWARE_DIR), "harness"],
            check=True,
            capture_output=True,
        )
    return HARNESS


def build_firmware() -> Path:
    """Build the firmware ELF with arduino-mk (a no-op when it is up to date)."""
    subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR)], check=True, capture_output=True)
    return DEFAULT_ELF


def pixy_frame_bytes(blocks: Iterable[Block]) -> bytes:
    """One PIXY (CMUcam5) frame as its SPI stream (protocol.pixy; empty when nothing is seen)."""
    return pixy.encode_frame(blocks, "big")


class FirmwareNode:
    """One simavr instance of the camera-node firmware (see the module docstring)."""

    def __init__(
        self,
        elf: Path | str = DEFAULT_ELF,
        node_id: int = 1,
        *,
        rate_ppm: float = 0.0,
        pixy_phase_us: int = 0,
        frame_period_us: int = 20_000,
        harness: Path | str | None = None,
    ) -> None:
        if not 1 <= node_id <= 254:
            raise ValueError(f"node_id must be 1..254, got {node_id}")
        exe = Path(harness) if harness is not None else build_harness()
        self.node_id = node_id
        self.now_us = 0
        self._last_rx_us = 0
        self._last_pixy_us = 0
        cmd = [str(exe), str(elf), "-n", str(node_id), "-f", str(frame_period_us)]
        cmd += ["-r", repr(float(rate_ppm))]
        if pixy_phase_us:
            cmd += ["-q", str(pixy_phase_us)]
        self._proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            bufsize=1,
        )
        first = self._readline()
        if first != "ready":
            self.close()
            raise FirmwareError(f"harness did not start: {first!r}")

    def _readline(self) -> str:
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline()
        if not line:
            raise FirmwareError(f"harness for node {self.node_id} exited")
        return line.strip()

    def _command(self, line: str) -> list[str]:
        assert self._proc.stdin is not None
        self._proc.stdin.write(line + "\n")
        self._proc.stdin.flush()
        out: list[str] = []
        while True:
            reply = self._readline()
            if reply.startswith("error"):
                raise FirmwareError(f"node {self.node_id}: {reply} (after {line[:60]!r})")
            if reply.startswith("ok"):
                self.now_us = max(self.now_us, int(reply.split()[1]))
                return out
            out.append(reply)

    def deliver(self, t_us: int, data: bytes) -> None:
        """Queue `data` for the node's UART RX from simulated time `t_us` on."""
        if t_us < self._last_rx_us:
            raise ValueError(f"deliver times must not decrease: {t_us} < {self._last_rx_us}")
        self._last_rx_us = t_us
        if data:
            self._command(f"rx {t_us} {data.hex()}")

    def set_pixy_frame(self, t_us: int, blocks: Sequence[Block]) -> None:
        """From `t_us` on, each PIXY frame holds `blocks` (largest first, as the camera sends)."""
        if t_us < self._last_pixy_us:
            raise ValueError(f"PIXY frame times must not decrease: {t_us} < {self._last_pixy_us}")
        self._last_pixy_us = t_us
        data = pixy_frame_bytes(blocks)
        self._command(f"pixy {t_us} {data.hex() if data else '-'}")

    def advance_to(self, t_us: int) -> list[tuple[int, bytes]]:
        """Run until `t_us`; the bytes the node sent meanwhile, as (time of first byte, run)."""
        runs: list[tuple[int, bytearray]] = []
        last = -1
        for line in self._command(f"run {t_us}"):
            _, t, byte = line.split()
            t_byte = int(t)
            # Bytes written back to back (within two byte times at 9600 baud) form one run.
            if runs and t_byte - last <= 2_100:
                runs[-1][1].append(int(byte, 16))
            else:
                runs.append((t_byte, bytearray((int(byte, 16),))))
            last = t_byte
        return [(t, bytes(b)) for t, b in runs]

    def close(self) -> None:
        if self._proc.poll() is None:
            try:
                assert self._proc.stdin is not None
                self._proc.stdin.write("quit\n")
                self._proc.stdin.flush()
                self._proc.wait(timeout=5)
            except (BrokenPipeError, subprocess.TimeoutExpired, OSError):
                self._proc.kill()
                self._proc.wait()

    def __enter__(self) -> FirmwareNode:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
