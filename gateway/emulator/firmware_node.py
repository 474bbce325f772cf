"""A camera node run as the real firmware: one simavr harness process per node.

`FirmwareNode` starts `firmware/arduino/build-sim/harness` (built with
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
  time of its first byte). `start_run` / `finish_run` split it in two, so that several
  nodes' harnesses run at the same time (one process each), and give every byte its time.
- `rate_ppm`: the node's resonator error; its `millis()` runs fast by that much against
  simulated time, as a real UNO's does against the gateway.
- The node id goes to EEPROM byte 0 before the CPU starts (harness `-n`), where the sketch
  reads it: one ELF serves every node.
- `pixy`: the camera on the node's SPI, `"cmucam5"` (default: it streams every frame's blocks
  unasked) or `"pixy2"` (harness `-p pixy2`: it answers the node's getVersion and getBlocks
  requests, once per frame, "busy" in between; `pixy2_boot_us` is how long it answers only
  "busy" after reset, as a booting Pixy2 does). The node must find out which by itself.

`deliver` and `set_pixy_frame` do not wait for the harness's answer; the answers (and any
error) are read by the next `finish_run` (or `advance_to`). The PIXY bytes come from
`pixy_frame_bytes`: the CMUcam5 SPI stream (words MSB first), or for a Pixy2 the payload of
its getBlocks answer (protocol.pixy; the harness wraps it in the answer packet itself).

`FirmwareCamera` is a FirmwareNode as a node of the emulator's world (gateway/emulator/
engine.py): the emulator's own PIXY camera model (camera.py) fills every PIXY frame of the
node, the node's XBee side is a time-ordered inbox, and what the node writes to its UART
comes back as decoded API frames stamped with the time their last byte left the UART.
"""

from __future__ import annotations

import contextlib
import heapq
import random
import shutil
import subprocess
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Literal

from gateway.emulator.camera import detect
from gateway.emulator.coordinator import PROCESS_US, byte_time_us
from gateway.emulator.node import NodeConfig
from gateway.emulator.world import Robot
from protocol import layout as L
from protocol import pixy as pixy_wire
from protocol import xbee as X
from protocol.messages import Block

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "firmware" / "arduino"
DEFAULT_ELF = FIRMWARE_DIR / "build-uno" / "wmsn_node.elf"
HARNESS = FIRMWARE_DIR / "build-sim" / "harness"
CPU_HZ = 16_000_000
EM_AVR = 83  # ELF e_machine of Atmel AVR
PIXY_FRAME_US = L.PIXY_FRAME_PERIOD_MS * 1000
# The soonest the node's XBee answers a frame (0x8B) after its last byte: its turnaround.
STATUS_LEAD_US = PROCESS_US
PixyType = Literal["cmucam5", "pixy2"]


class FirmwareError(RuntimeError):
    """The harness failed to start, rejected a command or the simulated CPU stopped."""


def check_elf(path: Path | str) -> Path:
    """`path` if it is a readable 32-bit AVR ELF file; FirmwareError saying what is wrong."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            head = f.read(20)
    except FileNotFoundError:
        raise FirmwareError(
            f"{p}: no such file (build it with `make -C firmware/arduino`)"
        ) from None
    except OSError as exc:
        raise FirmwareError(f"{p}: cannot read: {exc.strerror}") from None
    if len(head) < 20 or head[:4] != b"\x7fELF":
        raise FirmwareError(f"{p}: not an ELF file (first bytes {head[:4].hex() or 'none'})")
    machine = int.from_bytes(head[18:20], "little" if head[5] == 1 else "big")
    if head[4] != 1 or machine != EM_AVR:
        raise FirmwareError(
            f"{p}: not an AVR ELF (class {head[4]}, e_machine {machine}; expected 1 and "
            f"{EM_AVR}, as avr-gcc builds for the ATmega328P)"
        )
    return p


def build_harness() -> Path:
    """Build the simavr harness (a no-op when it is up to date); returns its path."""
    source = FIRMWARE_DIR / "sim" / "harness.c"
    if HARNESS.exists() and source.exists() and HARNESS.stat().st_mtime >= source.stat().st_mtime:
        return HARNESS  # what make would decide, without reading arduino-mk's makefiles
    if not (FIRMWARE_DIR / "Makefile").exists():
        raise FirmwareError(f"{FIRMWARE_DIR}: no firmware sources (run from a source checkout)")
    if shutil.which("make") is None:
        raise FirmwareError("make is needed to build the simavr harness")
    result = subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE_DIR), "harness"], capture_output=True, text=True
    )
    if result.returncode != 0:
        raise FirmwareError(
            "cannot build the simavr harness (Debian packages simavr libsimavr-dev libelf-dev "
            f"pkg-config):\n{result.stderr.strip() or result.stdout.strip()}"
        )
    return HARNESS


def build_firmware() -> Path:
    """Build the firmware ELF with arduino-mk (a no-op when it is up to date)."""
    subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR)], check=True, capture_output=True)
    return DEFAULT_ELF


def pixy_frame_bytes(blocks: Iterable[Block], camera: PixyType = "cmucam5") -> bytes:
    """One PIXY frame as the harness plays it (protocol.pixy; empty when nothing is seen):
    a CMUcam5's SPI stream, or the 14-byte blocks of a Pixy2's getBlocks answer."""
    if camera == "pixy2":
        return pixy_wire.encode_pixy2_blocks(list(blocks))
    return pixy_wire.encode_frame(blocks, "big")


class FirmwareNode:
    """One simavr instance of the camera-node firmware (see the module docstring)."""

    def __init__(
        self,
        elf: Path | str = DEFAULT_ELF,
        node_id: int = 1,
        *,
        rate_ppm: float = 0.0,
        pixy_phase_us: int = 0,
        frame_period_us: int = PIXY_FRAME_US,
        harness: Path | str | None = None,
        pixy: PixyType = "cmucam5",
        pixy2_boot_us: int = 0,
        focal_dpx: int | None = None,
    ) -> None:
        if not 1 <= node_id <= 254:
            raise ValueError(f"node_id must be 1..254, got {node_id}")
        if pixy not in ("cmucam5", "pixy2"):
            raise ValueError(f"pixy must be 'cmucam5' or 'pixy2', got {pixy!r}")
        if pixy2_boot_us < 0:
            raise ValueError(f"pixy2_boot_us must be >= 0, got {pixy2_boot_us}")
        self.pixy = pixy
        check_elf(elf)
        exe = Path(harness) if harness is not None else build_harness()
        self.node_id = node_id
        self.now_us = 0
        self._last_rx_us = 0
        self._last_pixy_us = 0
        self._sent: list[str] = []  # commands written whose answer is not read yet
        cmd = [str(exe), str(elf), "-n", str(node_id), "-f", str(frame_period_us)]
        cmd += ["-r", repr(float(rate_ppm))]
        if pixy_phase_us:
            cmd += ["-q", str(pixy_phase_us)]
        if pixy == "pixy2":
            cmd += ["-p", "pixy2", "-b", str(pixy2_boot_us)]
        if focal_dpx is not None:
            if not 1 <= focal_dpx <= 0xFFFE:
                raise ValueError(f"focal_dpx must be 1..65534 (0.1 px), got {focal_dpx}")
            cmd += ["-F", str(focal_dpx)]  # EEPROM bytes 1-2 (SPEC.md 5.5)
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

    def _write(self, line: str) -> None:
        assert self._proc.stdin is not None
        try:
            self._proc.stdin.write(line + "\n")
        except BrokenPipeError:
            raise FirmwareError(f"harness for node {self.node_id} exited") from None
        self._sent.append(line)

    def _answers(self) -> list[str]:
        """Read the answers of every command written; the `tx` lines they printed."""
        assert self._proc.stdin is not None
        try:
            self._proc.stdin.flush()
        except BrokenPipeError:
            raise FirmwareError(f"harness for node {self.node_id} exited") from None
        out: list[str] = []
        for line in self._sent:
            while True:
                reply = self._readline()
                if reply.startswith("error"):
                    self._sent = []
                    raise FirmwareError(f"node {self.node_id}: {reply} (after {line[:60]!r})")
                if reply.startswith("ok"):
                    self.now_us = max(self.now_us, int(reply.split()[1]))
                    break
                out.append(reply)
        self._sent = []
        return out

    def deliver(self, t_us: int, data: bytes) -> None:
        """Queue `data` for the node's UART RX from simulated time `t_us` on."""
        if t_us < self._last_rx_us:
            raise ValueError(f"deliver times must not decrease: {t_us} < {self._last_rx_us}")
        self._last_rx_us = t_us
        if data:
            self._write(f"rx {t_us} {data.hex()}")

    def set_pixy_frame(self, t_us: int, blocks: Sequence[Block]) -> None:
        """From `t_us` on, each PIXY frame holds `blocks` (largest first, as the camera sends)."""
        if t_us < self._last_pixy_us:
            raise ValueError(f"PIXY frame times must not decrease: {t_us} < {self._last_pixy_us}")
        self._last_pixy_us = t_us
        if self.pixy == "pixy2" and len(blocks) > pixy_wire.PIXY2_MAX_BLOCKS:
            raise ValueError(
                f"a Pixy2 answer holds at most {pixy_wire.PIXY2_MAX_BLOCKS} blocks, got {len(blocks)}"
            )
        data = pixy_frame_bytes(blocks, self.pixy)
        self._write(f"pixy {t_us} {data.hex() if data else '-'}")

    def start_run(self, t_us: int, stop_on_tx: bool = False) -> None:
        """Let the firmware run until `t_us`, or with `stop_on_tx` until it has written a byte
        (returns at once; `finish_run` collects, and `now_us` then says where it stopped)."""
        self._write(f"run {t_us} stop" if stop_on_tx else f"run {t_us}")
        assert self._proc.stdin is not None
        try:
            self._proc.stdin.flush()
        except BrokenPipeError:
            raise FirmwareError(f"harness for node {self.node_id} exited") from None

    def finish_run(self) -> list[tuple[int, int]]:
        """Wait for the run; every byte the node wrote to its UART meanwhile, as (t_us, byte)."""
        out = []
        for line in self._answers():
            _, t, byte = line.split()
            out.append((int(t), int(byte, 16)))
        return out

    def advance_to(self, t_us: int) -> list[tuple[int, bytes]]:
        """Run until `t_us`; the bytes the node sent meanwhile, as (time of first byte, run)."""
        self.start_run(t_us)
        runs: list[tuple[int, bytearray]] = []
        last = -1
        for t_byte, byte in self.finish_run():
            # Bytes written back to back (within two byte times at 9600 baud) form one run.
            if runs and t_byte - last <= 2_100:
                runs[-1][1].append(byte)
            else:
                runs.append((t_byte, bytearray((byte,))))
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
        for stream in (self._proc.stdin, self._proc.stdout):
            if stream is not None:
                with contextlib.suppress(BrokenPipeError, OSError):
                    stream.close()

    def __enter__(self) -> FirmwareNode:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class FirmwareCamera:
    """A camera node of the emulated world run as the real firmware (see the module docstring).

    Times here are true (gateway) microseconds; the harness counts from the node's reset at
    `cfg.clock.boot_us`. The node's resonator error is `cfg.clock.rate_ppm`; the PIXY's frame
    clock is the node's own (the harness ticks it on the CPU's cycle counter, first at
    `cfg.pixy_phase_us`), so `cfg.pixy_rate_ppm` and `cfg.clock.jitter_us` (the Python model's
    loop latency: the firmware has its own) are not used. Every PIXY frame gets the blocks
    `detect` gives for the robots at the frame's start.

    Stepping (driven by the engine, `start_step` then `finish_step`): everything the node
    wrote before `reached_us` is known. An input (`uart_in`) reaches the harness before the
    firmware gets to its time, in time order: `start_step(bound)` hands over the inputs no
    later input can precede (those before `reached_us + STATUS_LEAD_US`, the soonest an answer
    to a frame not yet written could come, and before `bound`, the soonest the engine can
    produce anything else), then runs the firmware to `bound` but never past the next input
    not handed over; outside a frame it stops at the node's first UART byte, and inside one it
    moves STATUS_LEAD_US at a time, so that the 0x8B for the frame cannot fall behind it.
    """

    def __init__(
        self,
        cfg: NodeConfig,
        robots: list[Robot],
        rng: random.Random,
        elf: Path | str,
        harness: Path | str | None = None,
    ) -> None:
        if cfg.camera is None or not cfg.detections:
            raise ValueError(f"node {cfg.node_id} has no camera: it cannot run the firmware")
        self.cfg = cfg
        self.robots = robots
        self.rng = rng
        self.boot_us = cfg.clock.boot_us
        self.fw = FirmwareNode(
            elf,
            cfg.node_id,
            rate_ppm=cfg.clock.rate_ppm,
            pixy_phase_us=cfg.pixy_phase_us,
            harness=harness,
            focal_dpx=cfg.focal_dpx if cfg.markers else None,
        )
        # The harness's PIXY timer: first tick at the phase (0: one period), then every period,
        # counted in CPU cycles at the nominal 16 MHz of a resonator off by rate_ppm.
        self._cycles_per_us = CPU_HZ / 1e6 * (1.0 + cfg.clock.rate_ppm * 1e-6)
        self._tick0 = (cfg.pixy_phase_us or PIXY_FRAME_US) * (CPU_HZ // 1_000_000)
        self._tick_cycles = PIXY_FRAME_US * (CPU_HZ // 1_000_000)
        self._tick = 0
        self._blocks: tuple[Block, ...] = ()
        self._inbox: list[tuple[int, bytes]] = []  # heap of (true time, bytes)
        self._running = False
        self.reached_us = 0
        self.mid_frame = False  # the node has started an API frame it has not finished
        self.decoder = X.FrameDecoder(2)
        self.pixy_frames = 0  # frames that showed at least one block
        self.steps = 0

    def uart_in(self, t_us: int, data: bytes) -> None:
        """Bytes the node's XBee starts passing to the Arduino's UART at true time `t_us`."""
        heapq.heappush(self._inbox, (t_us, data))  # same time: ordered by content, not by call

    def _blocks_at(self, t_us: float) -> tuple[Block, ...]:
        cam = self.cfg.camera
        assert cam is not None
        t = t_us / 1e6
        helmets = [(r.signature, r.position(t), r.helmet_radius) for r in self.robots]
        radius = L.MARKER_DIAMETER_MM / 2000.0
        helmets += [(L.MARKER_SIGNATURE, m, radius) for m in self.cfg.markers]
        blobs = detect(cam, helmets, self.cfg.blob_model, self.rng)
        return tuple(Block(b.signature, b.x, b.y, b.width, b.height) for b in blobs)

    def _show_pixy_frames(self, until_h: float) -> None:
        """Give the harness the blocks of every PIXY frame that starts by `until_h`."""
        while True:
            tick_h = (self._tick0 + self._tick * self._tick_cycles) / self._cycles_per_us
            if tick_h > until_h:
                return
            self._tick += 1
            blocks = self._blocks_at(self.boot_us + tick_h)
            if blocks:
                self.pixy_frames += 1
            if blocks != self._blocks:
                # Just before the tick, so that this frame (and not the one before) shows it.
                self.fw.set_pixy_frame(max(0, int(tick_h) - 1), blocks)
                self._blocks = blocks

    def start_step(self, bound_us: int) -> bool:
        """Start the firmware towards `bound_us` (see the class docstring); False if it
        cannot move now. No input the engine makes later may be due before `bound_us`."""
        if bound_us <= self.boot_us:  # not powered yet: nothing to run, nothing written
            self.reached_us = max(self.reached_us, bound_us)
            return False
        reached = max(self.reached_us, self.boot_us)
        safe = min(reached + STATUS_LEAD_US, bound_us)
        while self._inbox and self._inbox[0][0] < safe:
            t, data = heapq.heappop(self._inbox)
            if t < self.boot_us:
                continue  # the node was not powered: its UART heard nothing
            if t < reached:
                raise FirmwareError(
                    f"node {self.cfg.node_id}: input for {t} us came after the firmware ran to "
                    f"{reached} us (the engine stepped too far ahead)"
                )
            self.fw.deliver(t - self.boot_us, data)
        target = bound_us
        if self.mid_frame:
            target = min(target, reached + STATUS_LEAD_US)
        if self._inbox:
            target = min(target, self._inbox[0][0])
        if target <= reached:
            return False
        self._show_pixy_frames(target - self.boot_us)
        self.fw.start_run(target - self.boot_us, stop_on_tx=not self.mid_frame)
        self._running = True
        self.steps += 1
        return True

    def finish_step(self) -> list[tuple[int, X.Frame]]:
        """The API frames the node wrote during the step, each with the true time its last
        byte had left the node's UART (when the node's XBee has the whole frame)."""
        if not self._running:
            return []
        self._running = False
        byte_us = byte_time_us(1, self.cfg.baud)
        out: list[tuple[int, X.Frame]] = []
        for ht, b in self.fw.finish_run():
            if b == X.START_DELIMITER:  # AP=2 escapes it everywhere else
                self.mid_frame = True
            for frame in self.decoder.feed(bytes((b,))):
                out.append((self.boot_us + ht + byte_us, frame))
                self.mid_frame = False
        self.reached_us = self.boot_us + self.fw.now_us
        return out

    def close(self) -> None:
        self.fw.close()
