"""Property tests of the XBee codec: round trips, chunking, corruption, random bytes."""

from __future__ import annotations

from dataclasses import dataclass

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import xbee
from protocol.xbee import Frame, FrameDecoder, encode_frame, parse_frame_data

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u64 = st.one_of(
    st.sampled_from([xbee.COORDINATOR64, xbee.BROADCAST64, 0x0013A20040522BAA]),
    st.integers(0, 2**64 - 1),
)
command = st.binary(min_size=2, max_size=2)
data = st.binary(max_size=84)
node_id = st.text(st.characters(min_codepoint=1, max_codepoint=0xFF), max_size=20)

FRAMES: list[st.SearchStrategy[Frame]] = [
    st.builds(xbee.AtCommand, u8, command, st.binary(max_size=20)),
    st.builds(xbee.AtCommandQueue, u8, command, st.binary(max_size=20)),
    st.builds(xbee.TransmitRequest, u8, u64, u16, u8, u8, data),
    st.builds(xbee.ExplicitAddressingCommand, u8, u64, u16, u8, u8, u16, u16, u8, u8, data),
    st.builds(xbee.RemoteAtCommand, u8, u64, u16, u8, command, st.binary(max_size=20)),
    st.builds(xbee.AtCommandResponse, u8, command, u8, st.binary(max_size=20)),
    st.builds(xbee.ModemStatus, u8),
    st.builds(xbee.TransmitStatus, u8, u16, u8, u8, u8),
    st.builds(xbee.ReceivePacket, u64, u16, u8, data),
    st.builds(xbee.ExplicitRxIndicator, u64, u16, u8, u8, u16, u16, u8, data),
    st.builds(xbee.NodeIdentification, u64, u16, u8, u16, u64, node_id, u16, u8, u8, u16, u16),
    st.builds(xbee.RemoteAtResponse, u8, u64, u16, command, u8, st.binary(max_size=20)),
    st.builds(
        xbee.UnknownFrame,
        st.integers(0, 0xFF).filter(lambda t: t not in xbee._PARSERS),
        st.binary(max_size=40),
    ),
]
any_frame = st.one_of(FRAMES)
modes = st.sampled_from([1, 2])
fast = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])


def decode_chunked(decoder: FrameDecoder, stream: bytes, cuts: list[int]) -> list[Frame]:
    out: list[Frame] = []
    pos = 0
    for cut in [*sorted({c % (len(stream) + 1) for c in cuts}), len(stream)]:
        out += decoder.feed(stream[pos:cut])
        pos = cut
    return out


def assert_bytes_add_up(decoder: FrameDecoder) -> None:
    s = decoder.stats
    assert s.bytes == s.frame_bytes + s.discarded_bytes + decoder.buffered


def is_subsequence(wanted: list[Frame], got: list[Frame]) -> bool:
    it = iter(got)
    return all(any(w == g for g in it) for w in wanted)


@fast
@given(st.data())
def test_round_trip_every_frame_type(draw: st.DataObject) -> None:
    for strategy in FRAMES:
        frame = draw.draw(strategy)
        assert parse_frame_data(frame.frame_data()) == frame
        for mode in (1, 2):
            wire = encode_frame(frame, api_mode=mode)
            decoder = FrameDecoder(api_mode=mode)
            assert decoder.feed(wire) == [frame]
            assert decoder.stats.frame_bytes == len(wire)
            if mode == 2:
                assert wire.count(0x7E) == 1
                assert xbee.unescape(wire) == encode_frame(frame, api_mode=1)


@fast
@given(st.lists(any_frame, max_size=30), modes, st.lists(st.integers(0, 10_000), max_size=40))
def test_any_chunking_gives_the_same_frames(
    frames: list[Frame], mode: int, cuts: list[int]
) -> None:
    stream = b"".join(encode_frame(f, mode) for f in frames)
    decoder = FrameDecoder(api_mode=mode)
    assert decode_chunked(decoder, stream, cuts) == frames
    assert decoder.stats.frames == len(frames)
    assert decoder.stats.discarded_bytes == 0
    assert decoder.buffered == 0
    assert_bytes_add_up(decoder)


@fast
@given(st.lists(any_frame, min_size=1, max_size=10), modes)
def test_one_byte_at_a_time(frames: list[Frame], mode: int) -> None:
    stream = b"".join(encode_frame(f, mode) for f in frames)
    decoder = FrameDecoder(api_mode=mode)
    out: list[Frame] = []
    for i in range(len(stream)):
        out += decoder.feed(stream[i : i + 1])
    assert out == frames


def as_frame(body: bytes) -> Frame:
    try:
        return parse_frame_data(body)
    except xbee.FrameError:
        return xbee.UnknownFrame(body[0], body[1:])


def reference_decode(stream: bytes, mode: int, max_len: int) -> list[Frame]:
    """The documented semantics, written the obvious (slow) way over the whole stream."""
    out = []
    if mode == 2:
        # Every 0x7E starts a segment; unescape it (7D x -> x ^ 0x20) and take LEN + 3 bytes.
        for segment in stream.split(b"\x7e")[1:]:
            plain, i = bytearray(), 0
            while i < len(segment):
                if segment[i] == 0x7D:
                    if i + 1 == len(segment):
                        break
                    plain.append(segment[i + 1] ^ 0x20)
                    i += 2
                else:
                    plain.append(segment[i])
                    i += 1
            if len(plain) < 2:
                continue
            length = int.from_bytes(plain[:2], "big")
            complete = 0 < length <= max_len and len(plain) >= length + 3
            if complete and sum(plain[2 : length + 3]) & 0xFF == 0xFF:
                out.append(as_frame(bytes(plain[2 : length + 2])))
        return out
    # AP=1: try every 0x7E in turn; after a bad candidate, go on from the next byte.
    pos = 0
    while True:
        s = stream.find(0x7E, pos)
        if s < 0 or s + 3 > len(stream):
            return out
        length = int.from_bytes(stream[s + 1 : s + 3], "big")
        end = s + length + 4
        if not 0 < length <= max_len:
            pos = s + 1
        elif end > len(stream):
            return out
        elif sum(stream[s + 3 : end]) & 0xFF == 0xFF:
            out.append(as_frame(stream[s + 3 : end - 1]))
            pos = end
        else:
            pos = s + 1


@fast
@given(
    st.binary(max_size=3000),
    modes,
    st.integers(1, 300),
    st.lists(st.integers(0, 10_000), max_size=30),
)
def test_random_bytes_never_raise_and_chunking_changes_nothing(
    stream: bytes, mode: int, max_len: int, cuts: list[int]
) -> None:
    whole = FrameDecoder(api_mode=mode, max_frame_length=max_len)
    expected = whole.feed(stream)
    assert expected == reference_decode(stream, mode, max_len)
    chunked = FrameDecoder(api_mode=mode, max_frame_length=max_len)
    assert decode_chunked(chunked, stream, cuts) == expected
    assert chunked.stats == whole.stats
    assert chunked.buffered == whole.buffered
    assert_bytes_add_up(whole)


# Streams of 0x7E-heavy bytes: where a careless decoder rescans (and AP=1 uses prefix sums).
delimiter_heavy = st.lists(st.sampled_from([0x7E, 0x7D, 0x00, 0x01, 0x13, 0xFF]), max_size=3000)


@fast
@given(delimiter_heavy, modes, st.lists(st.integers(0, 10_000), max_size=30))
def test_delimiter_heavy_bytes_decode_alike_in_any_chunking(
    raw: list[int], mode: int, cuts: list[int]
) -> None:
    stream = bytes(raw)
    whole = FrameDecoder(api_mode=mode)
    expected = whole.feed(stream)
    assert expected == reference_decode(stream, mode, 256)
    chunked = FrameDecoder(api_mode=mode)
    assert decode_chunked(chunked, stream, cuts) == expected
    assert chunked.stats == whole.stats
    assert_bytes_add_up(chunked)


# --- corruption spliced into valid streams ------------------------------------------------


@dataclass(frozen=True)
class Piece:
    wire: bytes
    frame: Frame | None  # the good frame it carries, None for garbage and corrupted frames


@st.composite
def corrupted(draw: st.DrawFn, mode: int, clean: bool) -> bytes:
    """A bad frame: truncated, one byte changed, or an impossible length.

    ``clean`` (AP=1): no 0x7E after the leading delimiter, so the claim below stays exact.
    """
    frame = draw(any_frame)
    wire = bytearray(encode_frame(frame, mode))
    kind = draw(st.sampled_from(["truncate", "flip", "length"]))
    if kind == "truncate":
        del wire[draw(st.integers(1, len(wire) - 1)) :]
    elif kind == "flip":
        at = draw(st.integers(1, len(wire) - 1))
        wire[at] ^= draw(st.integers(1, 0xFF))
    else:
        wire[1:3] = draw(st.sampled_from([b"\x00\x00", b"\xff\xf0", b"\x01\x01"]))
    if clean and 0x7E in wire[1:]:
        wire[1:] = wire[1:].replace(b"\x7e", b"\x00")
    return bytes(wire)


@fast
@given(corrupted(1, clean=True))
def test_clean_corrupted_frames_keep_no_inner_delimiter(wire: bytes) -> None:
    # The AP=1 swallow claim rests on this; a truncated frame used to skip the clean step.
    assert 0x7E not in wire[1:]


@st.composite
def spliced_stream(draw: st.DrawFn, mode: int) -> list[Piece]:
    pieces: list[Piece] = []
    for _ in range(draw(st.integers(1, 25))):
        kind = draw(st.sampled_from(["good", "good", "garbage", "corrupt"]))
        if kind == "good":
            frame = draw(any_frame)
            wire = encode_frame(frame, mode)
            if mode == 1 and 0x7E in wire[1:]:
                continue  # AP=1 good frames carry no inner 0x7E (see the AP=1 test)
            pieces.append(Piece(wire, frame))
        elif kind == "garbage":
            garbage = draw(st.binary(min_size=1, max_size=60))
            if mode == 1:
                garbage = garbage.replace(b"\x7e", b"")
            pieces.append(Piece(garbage, None))
        else:
            pieces.append(Piece(draw(corrupted(mode, clean=mode == 1)), None))
    return pieces


@fast
@given(st.data())
def test_ap2_every_intact_frame_survives_garbage_and_corruption(draw: st.DataObject) -> None:
    # In AP=2 an unescaped 0x7E only starts frames, so whatever precedes or follows an intact
    # frame, the frame's own delimiter starts its segment and nothing can swallow it.
    pieces = draw.draw(spliced_stream(2))
    stream = b"".join(p.wire for p in pieces)
    decoder = FrameDecoder(api_mode=2)
    cuts = draw.draw(st.lists(st.integers(0, 10_000), max_size=20))
    out = decode_chunked(decoder, stream, cuts)
    good = [p.frame for p in pieces if p.frame is not None]
    assert is_subsequence(good, out)
    assert out == reference_decode(stream, 2, 256)
    assert_bytes_add_up(decoder)


def swallowed(stream: bytes, bad_starts: list[int], max_len: int) -> list[tuple[int, int]]:
    """Windows [s, e) that a bad region's 0x7E at s claims in AP=1: the declared length is
    plausible and its checksum happens to hold, or the window runs past the end of the stream
    (the decoder waits for it)."""
    windows = []
    for s in bad_starts:
        if s + 3 > len(stream):
            windows.append((s, len(stream) + 1))
            continue
        length = int.from_bytes(stream[s + 1 : s + 3], "big")
        if not 0 < length <= max_len:
            continue
        end = s + length + 4
        if end > len(stream) or sum(stream[s + 3 : end]) & 0xFF == 0xFF:
            windows.append((s, end))
    return windows


@fast
@given(st.data())
def test_ap1_every_untouched_frame_survives_garbage_and_corruption(draw: st.DataObject) -> None:
    # AP=1: any 0x7E may start a frame, so a bad frame's delimiter whose declared length covers
    # what follows can swallow a good frame when that window's checksum holds by chance (1 in
    # 256), or hold it back while the window is incomplete. The generator keeps 0x7E out of
    # good frames' insides, garbage and corrupted frames' insides, so the only bad candidates
    # are corrupted frames' delimiters. "Untouched" = starting outside every such window.
    pieces = draw.draw(spliced_stream(1))
    stream = b"".join(p.wire for p in pieces)
    bad_starts, good_starts = [], []
    offset = 0
    for p in pieces:
        if p.frame is not None:
            good_starts.append((offset, p.frame))
        elif p.wire[:1] == b"\x7e":
            bad_starts.append(offset)
        offset += len(p.wire)
    windows = swallowed(stream, bad_starts, 256)
    untouched = [f for at, f in good_starts if not any(s < at < e for s, e in windows)]
    decoder = FrameDecoder(api_mode=1)
    cuts = draw.draw(st.lists(st.integers(0, 10_000), max_size=20))
    out = decode_chunked(decoder, stream, cuts)
    assert is_subsequence(untouched, out)
    assert out == reference_decode(stream, 1, 256)
    assert_bytes_add_up(decoder)


def test_ap1_resyncs_on_a_delimiter_inside_a_bad_frame() -> None:
    good = encode_frame(xbee.ModemStatus(2), 1)
    # A frame declaring 6 bytes whose checksum fails; a good frame starts at its 2nd data byte.
    bad = b"\x7e\x00\x06\x90" + good + b"\x00"
    decoder = FrameDecoder(api_mode=1)
    assert decoder.feed(bad) == [xbee.ModemStatus(2)]
    assert decoder.stats.checksum_errors == 1
    assert decoder.stats.discarded_bytes == 4 + 1


def test_ap2_truncated_frame_is_cut_at_the_next_delimiter() -> None:
    good = encode_frame(xbee.ModemStatus(6), 2)
    truncated = encode_frame(xbee.ReceivePacket(1, 2, 3, b"abc"), 2)[:9]
    decoder = FrameDecoder(api_mode=2)
    assert decoder.feed(truncated + good) == [xbee.ModemStatus(6)]
    assert decoder.stats.truncated_frames == 1
    assert decoder.stats.discarded_bytes == 9


def test_impossible_lengths_are_counted_and_skipped() -> None:
    good = encode_frame(xbee.ModemStatus(1), 2)
    decoder = FrameDecoder(api_mode=2, max_frame_length=100)
    assert decoder.feed(b"\x7e\x00\x00" + b"\x7e\x01\x00\x90" + good) == [xbee.ModemStatus(1)]
    assert decoder.stats.empty_frames == 1
    assert decoder.stats.oversize_frames == 1
    decoder1 = FrameDecoder(api_mode=1, max_frame_length=100)
    assert decoder1.feed(b"\x7e\x00\x00" + b"\x7e\x01\x00\x90" + good) == [xbee.ModemStatus(1)]
    assert decoder1.stats.empty_frames == 1
    assert decoder1.stats.oversize_frames == 1


def test_escape_split_across_chunks() -> None:
    frame = xbee.TransmitStatus(1, 0x7D84, 0, 0, 1)
    wire = encode_frame(frame, 2)
    at = wire.index(0x7D) + 1  # cut between 0x7D and the escaped byte
    decoder = FrameDecoder(api_mode=2)
    assert decoder.feed(wire[:at]) == []
    assert decoder.feed(wire[at:]) == [frame]
