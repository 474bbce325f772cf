"""PIXY (CMUcam5) block streams, as the camera sends them to the Arduino.

The emulator and the firmware tests play the camera with these bytes; the firmware's own
client (firmware/arduino/src/pixy.cpp) parses them on the node. Words are 16-bit; over
SPI each word goes most significant byte first (`byte_order="big"`), over UART and I2C
least significant first (`"little"`).

A frame is an extra sync word, then one record per block: sync (0xAA55, or 0xAA56 for a
colour-code block), checksum (16-bit wrapping sum of the words after it), signature, x,
y, width, height, and for colour codes the angle (int16 degrees). An idle camera sends
0x0000 words; a camera that sees nothing sends no frame at all.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

from protocol.messages import Block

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
