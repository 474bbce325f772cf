"""PIXY (CMUcam5) block streams, as the camera sends them to the Arduino.

The emulator and the firmware tests play the camera with these bytes; the firmware's own
client (firmware/arduino/src/pixy.cpp) parses them on the node. Words are 16-bit; over
SPI each word goes most significant byte first (`byte_order="big"`), over UART and I2C
least significant first (`"little"`).

A frame is an extra sync word, then one record per block: sync (0xAA55, or 0xAA56 for a
colour-code block), checksum (16-bit wrapping sum of the words after it), signature, x,
y, width, height, and for colour codes the angle (int16 degrees). An idle camera sends
0x0000 words; a camera that sees nothing sends no frame at all.

Pixy2 (second half of this module) is silent until asked: the master sends a request packet
`ae c1 type len payload` and the camera answers `af c1 type len checksum payload`, the checksum
the 16-bit sum of the payload bytes, every multi-byte value little-endian, on SPI, I2C and UART
alike (Pixy2 serial protocol reference). The node asks getVersion (0x0e, answered 0x0f) to tell
a Pixy2 from a CMUcam5, then getBlocks (0x20: sigmap, maxBlocks; answered 0x21 with 14-byte
blocks, or error 0x03 "busy" while no new frame is ready). The emulator and the firmware tests
play a Pixy2 with these bytes; `decode_pixy2_response` checks what a parser must check.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

from protocol.messages import Block, DecodeError

SYNC = 0xAA55
SYNC_CC = 0xAA56
IDLE = 0x0000
MAX_BLOCKS = 135  # what one 20 ms frame can carry at 1 MHz SPI, per the porting guide

ByteOrder = Literal["big", "little"]


def block_words(block: Block) -> list[int]:
    """The words of one block record, sync word first."""
    fields = [block.signature, block.x, block.y, block.width, block.height]
    if block.is_color_code:
        fields.append(block.angle & 0xFFFF)
    return [SYNC_CC if block.is_color_code else SYNC, sum(fields) & 0xFFFF, *fields]


def frame_words(blocks: Iterable[Block]) -> list[int]:
    """The words of one frame: the frame's extra sync word, then each block's record.

    An empty list when there are no blocks: the camera then sends nothing.
    """
    records = [w for b in blocks for w in block_words(b)]
    if not records:
        return []
    return [SYNC, *records]


def encode_frame(blocks: Iterable[Block], byte_order: ByteOrder = "big") -> bytes:
    """One frame as bytes on the wire (SPI: big-endian words)."""
    return b"".join(w.to_bytes(2, byte_order) for w in frame_words(blocks))


def decode_frames(data: bytes, byte_order: ByteOrder = "big") -> list[list[Block]]:
    """Split a byte stream into frames of blocks; records with a bad checksum are skipped.

    The stream must start on a word boundary. Idle words between frames are ignored.
    """
    words = [int.from_bytes(data[i : i + 2], byte_order) for i in range(0, len(data) - 1, 2)]
    frames: list[list[Block]] = []
    current: list[Block] | None = None
    i = 0
    while i < len(words):
        w = words[i]
        if w in (SYNC, SYNC_CC):
            # Two sync words in a row (the second of either kind) start a new frame.
            if w == SYNC and i + 1 < len(words) and words[i + 1] in (SYNC, SYNC_CC):
                current = []
                frames.append(current)
                i += 1
                continue
            n = 6 if w == SYNC_CC else 5
            rec = words[i + 1 : i + 2 + n]
            if len(rec) < n + 1:
                break
            checksum, fields = rec[0], rec[1:]
            if current is not None and sum(fields) & 0xFFFF == checksum:
                sig, x, y, width, height = fields[:5]
                angle = (
                    fields[5] - 0x10000
                    if n == 6 and fields[5] >= 0x8000
                    else (fields[5] if n == 6 else 0)
                )
                current.append(Block(sig, x, y, width, height, angle))
            i += 2 + n
            continue
        i += 1
    return frames


# --- Pixy2 ---------------------------------------------------------------------------------
PIXY2_REQUEST_SYNC = b"\xae\xc1"  # 0xc1ae little-endian
PIXY2_RESPONSE_SYNC = b"\xaf\xc1"  # 0xc1af: a response that carries a checksum
PIXY2_TYPE_RESULT = 0x01
PIXY2_TYPE_ERROR = 0x03
PIXY2_TYPE_VERSION_REQUEST = 0x0E
PIXY2_TYPE_VERSION = 0x0F
PIXY2_TYPE_BLOCKS_REQUEST = 0x20
PIXY2_TYPE_BLOCKS = 0x21
PIXY2_RESULT_ERROR = -1
PIXY2_RESULT_BUSY = -2  # no new frame since the last getBlocks; or still booting
PIXY2_BLOCK_SIZE = 14  # signature, x, y, width, height, angle (int16), index, age (uint8)
PIXY2_MAX_BLOCKS = 0xFF // PIXY2_BLOCK_SIZE  # 18: what one answer's 255-byte payload holds
PIXY2_VERSION_SIZE = 16  # hardware, fw major, minor, build, firmware type (10 chars)
PIXY2_SIG_ALL = 0xFF  # sigmap bits 0..6: signatures 1..7; bit 7: colour codes
PIXY2_WIDTH, PIXY2_HEIGHT = 316, 208  # x 0..315, y 0..207


@dataclass(frozen=True, slots=True)
class Pixy2Packet:
    """One Pixy2 packet: its type and its payload (at most 255 bytes)."""

    type: int
    payload: bytes = b""

    def __post_init__(self) -> None:
        if not 0 <= self.type <= 0xFF:
            raise ValueError(f"type={self.type} is outside 0..255")
        if len(self.payload) > 0xFF:
            raise ValueError(f"a payload holds at most 255 bytes, got {len(self.payload)}")


@dataclass(frozen=True, slots=True)
class Pixy2Version:
    """The getVersion answer (payload of a 0x0f response)."""

    hardware: int
    firmware_major: int
    firmware_minor: int
    firmware_build: int
    firmware_type: str


def pixy2_checksum(payload: bytes) -> int:
    """The 16-bit wrapping sum of the payload bytes."""
    return sum(payload) & 0xFFFF


def encode_pixy2_request(packet: Pixy2Packet) -> bytes:
    """A request as the master sends it: sync ae c1, type, length, payload (no checksum)."""
    return PIXY2_REQUEST_SYNC + bytes((packet.type, len(packet.payload))) + packet.payload


def encode_pixy2_response(packet: Pixy2Packet) -> bytes:
    """A response as the camera sends it: sync af c1, type, length, checksum, payload."""
    head = PIXY2_RESPONSE_SYNC + bytes((packet.type, len(packet.payload)))
    return head + pixy2_checksum(packet.payload).to_bytes(2, "little") + packet.payload


def decode_pixy2_request(data: bytes) -> Pixy2Packet:
    """Exactly one request packet; DecodeError says what is wrong and where."""
    if data[:2] != PIXY2_REQUEST_SYNC:
        raise DecodeError(
            f"expected sync ae c1, got {data[:2].hex() or 'nothing'}", field="sync", offset=0
        )
    if len(data) < 4:
        raise DecodeError(f"header needs 4 bytes, got {len(data)}", field="length", offset=3)
    return Pixy2Packet(data[2], _payload(data, 4, data[3]))


def decode_pixy2_response(data: bytes) -> Pixy2Packet:
    """Exactly one checksummed response packet; DecodeError says what is wrong and where."""
    if data[:2] != PIXY2_RESPONSE_SYNC:
        raise DecodeError(
            f"expected sync af c1, got {data[:2].hex() or 'nothing'}", field="sync", offset=0
        )
    if len(data) < 6:
        raise DecodeError(f"header needs 6 bytes, got {len(data)}", field="checksum", offset=4)
    payload = _payload(data, 6, data[3])
    want = int.from_bytes(data[4:6], "little")
    if pixy2_checksum(payload) != want:
        raise DecodeError(
            f"checksum {want:#06x} does not match the payload's sum {pixy2_checksum(payload):#06x}",
            field="checksum",
            offset=4,
        )
    return Pixy2Packet(data[2], payload)


def _payload(data: bytes, start: int, length: int) -> bytes:
    if len(data) != start + length:
        raise DecodeError(
            f"length byte says {length} payload bytes, {len(data) - start} follow",
            field="length",
            offset=3,
        )
    return data[start:]


def get_version_request() -> bytes:
    """getVersion: ae c1 0e 00."""
    return encode_pixy2_request(Pixy2Packet(PIXY2_TYPE_VERSION_REQUEST))


def get_blocks_request(sigmap: int = PIXY2_SIG_ALL, max_blocks: int = 0xFF) -> bytes:
    """getBlocks: ae c1 20 02 sigmap maxBlocks."""
    return encode_pixy2_request(Pixy2Packet(PIXY2_TYPE_BLOCKS_REQUEST, bytes((sigmap, max_blocks))))


def encode_pixy2_version(v: Pixy2Version) -> bytes:
    """The 16-byte payload of a getVersion answer (firmware type NUL-padded to 10 bytes)."""
    name = v.firmware_type.encode("ascii")
    if len(name) > 10:
        raise ValueError(f"firmware type holds at most 10 characters, got {v.firmware_type!r}")
    return (
        v.hardware.to_bytes(2, "little")
        + bytes((v.firmware_major, v.firmware_minor))
        + v.firmware_build.to_bytes(2, "little")
        + name.ljust(10, b"\0")
    )


def decode_pixy2_version(payload: bytes) -> Pixy2Version:
    if len(payload) != PIXY2_VERSION_SIZE:
        raise DecodeError(
            f"a version payload is {PIXY2_VERSION_SIZE} bytes, got {len(payload)}",
            field="length",
            offset=3,
        )
    return Pixy2Version(
        int.from_bytes(payload[0:2], "little"),
        payload[2],
        payload[3],
        int.from_bytes(payload[4:6], "little"),
        payload[6:].split(b"\0", 1)[0].decode("ascii", "replace"),
    )


def encode_pixy2_blocks(blocks: Sequence[Block], ages: Sequence[int] | None = None) -> bytes:
    """The payload of a getBlocks answer: one 14-byte record per block, in the order given.

    The tracking index of a block is its position; its age (frames tracked) defaults to 1.
    """
    out = bytearray()
    for i, b in enumerate(blocks):
        age = 1 if ages is None else ages[i]
        for v in (b.signature, b.x, b.y, b.width, b.height, b.angle & 0xFFFF):
            out += v.to_bytes(2, "little")
        out += bytes((i & 0xFF, age))
    return bytes(out)


def decode_pixy2_blocks(payload: bytes) -> list[Block]:
    """The blocks of a getBlocks answer's payload (tracking index and age are dropped)."""
    if len(payload) % PIXY2_BLOCK_SIZE:
        raise DecodeError(
            f"{len(payload)} payload bytes are not whole {PIXY2_BLOCK_SIZE}-byte blocks",
            field="length",
            offset=3,
        )
    blocks = []
    for off in range(0, len(payload), PIXY2_BLOCK_SIZE):
        f = [int.from_bytes(payload[off + 2 * k : off + 2 * k + 2], "little") for k in range(6)]
        angle = f[5] - 0x10000 if f[5] >= 0x8000 else f[5]
        try:
            blocks.append(Block(f[0], f[1], f[2], f[3], f[4], angle))
        except ValueError as exc:
            raise DecodeError(str(exc), field="block", offset=6 + off) from None
    return blocks


def pixy2_error_response(result: int) -> bytes:
    """An error answer (type 0x03) carrying one signed result byte, e.g. PIXY2_RESULT_BUSY."""
    return encode_pixy2_response(Pixy2Packet(PIXY2_TYPE_ERROR, bytes((result & 0xFF,))))
