"""PIXY block streams: the words the camera sends, and their parsing."""

from __future__ import annotations

from protocol.messages import Block
from protocol.pixy import SYNC, SYNC_CC, decode_frames, encode_frame, frame_words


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
