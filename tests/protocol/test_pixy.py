"""PIXY block streams: the words the camera sends, and their parsing."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from protocol.messages import Block, DecodeError
from protocol.pixy import (
    PIXY2_RESULT_BUSY,
    PIXY2_TYPE_BLOCKS,
    PIXY2_TYPE_ERROR,
    PIXY2_TYPE_VERSION,
    SYNC,
    SYNC_CC,
    Pixy2Packet,
    Pixy2Version,
    decode_frames,
    decode_pixy2_blocks,
    decode_pixy2_request,
    decode_pixy2_response,
    decode_pixy2_version,
    encode_frame,
    encode_pixy2_blocks,
    encode_pixy2_response,
    encode_pixy2_version,
    frame_words,
    get_blocks_request,
    get_version_request,
    pixy2_error_response,
)


def test_frame_words_follow_the_porting_guide() -> None:
    plain = Block(1, 160, 100, 20, 30)
    words = frame_words([plain])
    assert words == [SYNC, SYNC, 1 + 160 + 100 + 20 + 30, 1, 160, 100, 20, 30]
    cc = Block(0o12, 10, 20, 30, 40, -45)
    words = frame_words([cc])
    assert words[:2] == [SYNC, SYNC_CC]
    assert words[-1] == (-45) & 0xFFFF
    assert words[2] == (0o12 + 10 + 20 + 30 + 40 + ((-45) & 0xFFFF)) & 0xFFFF


def test_spi_bytes_are_big_endian_and_uart_little() -> None:
    b = Block(1, 2, 3, 4, 5)
    assert encode_frame([b])[:4] == b"\xaa\x55\xaa\x55"
    assert encode_frame([b], "little")[4:6] == (15).to_bytes(2, "little")
    assert encode_frame([]) == b""


def test_stream_round_trip_with_idle_words_and_a_corrupted_record() -> None:
    f1 = [Block(1, 100, 50, 10, 12), Block(0o21, 5, 6, 7, 8, 90)]
    f2 = [Block(2, 319, 199, 320, 200)]
    bad = bytearray(encode_frame([Block(3, 1, 1, 1, 1)]))
    bad[-1] ^= 0xFF  # breaks its checksum
    stream = b"\x00\x00" * 3 + encode_frame(f1) + b"\x00\x00" + bytes(bad) + encode_frame(f2)
    assert decode_frames(stream) == [f1, [], f2]


# --- Pixy2 ---------------------------------------------------------------------------------
def test_pixy2_requests_match_the_protocol_reference() -> None:
    # Pixy2 serial protocol reference: getVersion "174 193 14 0", getBlocks "174 193 32 2
    # sigmap maxBlocks" (sigmap 255 = all signatures, maxBlocks 255 = all blocks).
    assert get_version_request() == bytes((174, 193, 14, 0))
    assert get_blocks_request() == bytes((174, 193, 32, 2, 255, 255))
    assert get_blocks_request(0b101, 3) == bytes.fromhex("aec1 2002 0503")
    assert decode_pixy2_request(get_blocks_request(1, 2)) == Pixy2Packet(0x20, b"\x01\x02")


def test_pixy2_blocks_response_layout_and_round_trip() -> None:
    blocks = [Block(1, 315, 207, 316, 208), Block(0o12, 10, 20, 30, 40, -45)]
    wire = encode_pixy2_response(Pixy2Packet(PIXY2_TYPE_BLOCKS, encode_pixy2_blocks(blocks)))
    # af c1, type 33, length 28, checksum (sum of the 28 payload bytes, little-endian), then
    # per block: signature, x, y, width, height, angle (little-endian int16), index, age.
    assert wire[:4] == bytes((0xAF, 0xC1, 33, 28))
    assert wire[6:20] == bytes.fromhex("0100 3b01 cf00 3c01 d000 0000 00 01")
    assert wire[20:34] == bytes.fromhex("0a00 0a00 1400 1e00 2800 d3ff 01 01")
    assert int.from_bytes(wire[4:6], "little") == sum(wire[6:])
    packet = decode_pixy2_response(wire)
    assert packet.type == PIXY2_TYPE_BLOCKS
    assert decode_pixy2_blocks(packet.payload) == blocks


def test_pixy2_empty_frame_and_busy_error() -> None:
    empty = encode_pixy2_response(Pixy2Packet(PIXY2_TYPE_BLOCKS))
    assert empty == bytes.fromhex("afc1 2100 0000")
    assert decode_pixy2_blocks(decode_pixy2_response(empty).payload) == []
    busy = pixy2_error_response(PIXY2_RESULT_BUSY)
    assert busy == bytes.fromhex("afc1 0301 fe00 fe")
    assert decode_pixy2_response(busy) == Pixy2Packet(PIXY2_TYPE_ERROR, b"\xfe")


def test_pixy2_version_round_trip() -> None:
    v = Pixy2Version(0x2200, 3, 0, 18, "general")
    payload = encode_pixy2_version(v)
    assert len(payload) == 16 and payload[:6] == bytes.fromhex("0022 0300 1200")
    assert payload[6:] == b"general\0\0\0"
    wire = encode_pixy2_response(Pixy2Packet(PIXY2_TYPE_VERSION, payload))
    assert decode_pixy2_version(decode_pixy2_response(wire).payload) == v


@pytest.mark.parametrize(
    ("mutate", "field", "offset"),
    [
        (lambda w: b"\xae" + w[1:], "sync", 0),  # a request's sync where a response's is due
        (lambda w: w[:5], "checksum", 4),  # truncated header
        (lambda w: w[:-1], "length", 3),  # truncated payload
        (lambda w: w + b"\x00", "length", 3),  # trailing byte
        (lambda w: w[:-1] + bytes((w[-1] ^ 1,)), "checksum", 4),  # corrupted payload
    ],
)
def test_pixy2_bad_responses_say_what_and_where(
    mutate: Callable[[bytes], bytes], field: str, offset: int
) -> None:
    wire = encode_pixy2_response(
        Pixy2Packet(PIXY2_TYPE_BLOCKS, encode_pixy2_blocks([Block(2, 1, 2, 3, 4)]))
    )
    with pytest.raises(DecodeError) as info:
        decode_pixy2_response(mutate(wire))
    assert (info.value.field, info.value.offset) == (field, offset)


def test_pixy2_blocks_payload_must_be_whole_blocks() -> None:
    with pytest.raises(DecodeError, match="not whole 14-byte blocks"):
        decode_pixy2_blocks(bytes(15))
    with pytest.raises(DecodeError, match="signature=0"):
        decode_pixy2_blocks(bytes(14))
