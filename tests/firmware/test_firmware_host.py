"""The firmware's plain C++ logic, built with g++ (host/driver.cpp), against `protocol`.

For the same inputs the C++ must produce exactly the bytes `protocol` produces, and
`protocol` must decode everything the C++ emits; the XBee frames are also checked against
digi-xbee, and the clock and interpolation against SPEC.md section 5 written out in Python.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pytest
from digi.xbee.models.address import XBee16BitAddress, XBee64BitAddress
from digi.xbee.packets.common import TransmitPacket
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.emulator.node import interpolate as emulator_interpolate
from protocol import layout as L
from protocol import pixy, xbee
from protocol.messages import (
    Block,
    DetectionReport,
    KeyFrame,
    NodeStatus,
    SyncBeacon,
    crc16,
    decode,
    encode,
)

if TYPE_CHECKING:
    from conftest import HostDriver

pytestmark = pytest.mark.firmware
FAST = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)

blocks = st.builds(
    Block,
    signature=st.one_of(st.integers(1, 7), st.integers(8, 0o77777)),
    x=st.integers(0, 319),
    y=st.integers(0, 199),
    width=st.integers(0, 320),
    height=st.integers(0, 200),
    angle=st.integers(-180, 180),
)


@st.composite
def reports(draw: st.DrawFn) -> DetectionReport:
    t0 = draw(st.integers(0, 0xFFFFFFFF - 0xFFFF))
    kf0 = KeyFrame(t0, tuple(draw(st.lists(blocks, max_size=3))), draw(st.integers(0, 15)))
    kf1 = KeyFrame(
        t0 + draw(st.integers(0, 0xFFFF)),
        tuple(draw(st.lists(blocks, max_size=3))),
        draw(st.integers(0, 15)),
    )
    return DetectionReport(
        node_id=draw(st.integers(1, 254)),
        seq=draw(st.integers(0, 0xFFFF)),
        beacon_seq=draw(st.integers(0, 0xFFFF)),
        beacon_local_ms=draw(st.integers(0, 0xFFFFFFFF)),
        flags=draw(st.integers(0, 0xFF)),
        key_frames=(kf0, kf1),
        skew_ppm=draw(st.integers(-L.SKEW_LIMIT_PPM, L.SKEW_LIMIT_PPM)),
    )


def _block_args(b: Block) -> str:
    return f"{b.signature} {b.x} {b.y} {b.width} {b.height} {b.angle}"


def _report_line(r: DetectionReport) -> str:
    k0, k1 = r.key_frames
    head = (
        f"report {r.node_id} {r.flags} {r.seq} {r.beacon_seq} {r.beacon_local_ms} {r.skew_ppm} "
        f"{k0.time_ms} {len(k0.blocks)} {k0.dropped} {k1.time_ms} {len(k1.blocks)} {k1.dropped}"
    )
    return " ".join([head, *(_block_args(b) for b in k0.blocks + k1.blocks)])


def test_crc_check_value(host: HostDriver) -> None:
    assert int(host.one("crc " + b"123456789".hex())) == 0x29B1


@FAST
@given(data=st.binary(min_size=1, max_size=80))
def test_crc_matches_protocol(host: HostDriver, data: bytes) -> None:
    assert int(host.one("crc " + data.hex())) == crc16(data)


@FAST
@given(report=reports())
def test_detection_report_bytes_match_protocol(host: HostDriver, report: DetectionReport) -> None:
    wire = bytes.fromhex(host.one(_report_line(report)))
    assert len(wire) == 72
    assert wire == encode(report)
    assert decode(wire) == report


def test_detection_report_saturates_out_of_range_geometry(host: HostDriver) -> None:
    # A corrupt camera word must not wrap into a plausible position: x=600 goes out as 511.
    line = "report 5 24 1 2 3 0 1000 1 0 1500 0 0 1 600 300 700 400 -700"
    report = decode(bytes.fromhex(host.one(line)))
    assert isinstance(report, DetectionReport)
    assert report.key_frames[0].blocks == (Block(1, 511, 255, 511, 255, -512),)


statuses = st.builds(
    NodeStatus,
    node_id=st.integers(1, 254),
    seq=st.integers(0, 0xFFFF),
    flags=st.integers(0, 0xFF),
    fw_major=st.integers(0, 255),
    fw_minor=st.integers(0, 255),
    uptime_ms=st.integers(0, 0xFFFFFFFF),
    free_ram=st.integers(0, 0xFFFF),
    pixy_type=st.integers(0, 2),
    reset_cause=st.integers(0, 255),
    reports_sent=st.integers(0, 0xFFFF),
    tx_failures=st.integers(0, 0xFFFF),
    beacons_received=st.integers(0, 0xFFFF),
    pixy_errors=st.integers(0, 0xFFFF),
    pixy_frames=st.integers(0, 0xFFFF),
)


@FAST
@given(status=statuses)
def test_node_status_bytes_match_protocol(host: HostDriver, status: NodeStatus) -> None:
    s = status
    line = (
        f"status {s.node_id} {s.flags} {s.seq} {s.fw_major} {s.fw_minor} {s.uptime_ms} "
        f"{s.free_ram} {s.pixy_type} {s.reset_cause} {s.reports_sent} {s.tx_failures} "
        f"{s.beacons_received} {s.pixy_errors} {s.pixy_frames}"
    )
    wire = bytes.fromhex(host.one(line))
    assert wire == encode(status)
    assert decode(wire) == status


beacons = st.builds(
    SyncBeacon,
    beacon_seq=st.integers(0, 0xFFFF),
    gateway_time_ms=st.integers(0, 0xFFFFFFFF),
    node_id=st.integers(1, 255),
    flags=st.integers(0, 3),
    keyframe_period_ms=st.just(500),
    report_period_ms=st.just(1000),
    slot_offset_ms=st.one_of(st.integers(0, 999), st.just(L.SB_SLOT_DERIVE)),
    slot_length_ms=st.integers(1, 1000),
    sync_period_ms=st.integers(1, 0xFFFF),
    latency_us=st.integers(0, 0xFFFF),
)


def _beacon_fields(b: SyncBeacon) -> str:
    return (
        f"{b.node_id} {b.flags} {b.beacon_seq} {b.gateway_time_ms} {b.keyframe_period_ms} "
        f"{b.report_period_ms} {b.slot_offset_ms} {b.slot_length_ms} {b.sync_period_ms} {b.latency_us}"
    )


@FAST
@given(beacon=beacons, node_id=st.integers(1, 254))
def test_sync_beacon_bytes_and_parse_match_protocol(
    host: HostDriver, beacon: SyncBeacon, node_id: int
) -> None:
    wire = encode(beacon)
    assert bytes.fromhex(host.one("beacon " + _beacon_fields(beacon))) == wire
    assert host.one("parse_beacon " + wire.hex()) == "ok " + _beacon_fields(beacon)
    assert int(host.one(f"slot {node_id} " + _beacon_fields(beacon))) == beacon.slot_for(node_id)


def test_beacon_parser_rejects_what_protocol_rejects(host: HostDriver) -> None:
    wire = bytearray(encode(SyncBeacon(beacon_seq=7, gateway_time_ms=123_456)))
    bad_crc = bytes(wire[:-1]) + bytes((wire[-1] ^ 1,))
    assert host.one("parse_beacon " + bad_crc.hex()) == "err 3"
    assert host.one("parse_beacon " + bytes(wire[:-1]).hex()) == "err 2"
    report = encode(DetectionReport(1, 0, 0, 0, 0, (KeyFrame(0), KeyFrame(500))))
    assert host.one("parse_beacon " + report.hex()) == "err 1"
    wire[1] = 2  # a newer version: protocol keeps it as UnknownMessage; the node ignores it
    wire[-2:] = crc16(bytes(wire[:-2])).to_bytes(2, "big")
    assert host.one("parse_beacon " + bytes(wire).hex()) == "err 4"


@FAST
@given(rf=st.binary(min_size=0, max_size=84), frame_id=st.integers(1, 255))
def test_transmit_request_matches_protocol_and_digi_xbee(
    host: HostDriver, rf: bytes, frame_id: int
) -> None:
    wire = bytes.fromhex(host.one(f"tx {frame_id} 0 {rf.hex() or '-'}"))
    ours = xbee.encode_frame(xbee.TransmitRequest(frame_id, 0, 0xFFFE, 0, 0, rf), api_mode=2)
    digi = TransmitPacket(
        frame_id,
        XBee64BitAddress.from_hex_string("0000000000000000"),
        XBee16BitAddress.from_hex_string("FFFE"),
        0,
        0,
        rf_data=rf,
    ).output(escaped=True)
    assert wire == ours == bytes(digi)


def test_transmit_request_escapes_length_and_checksum(host: HostDriver) -> None:
    # 3 bytes of RF data make LEN 0x0011 (XON): the length byte itself must be escaped.
    wire = bytes.fromhex(host.one("tx 1 0 000000"))
    assert wire[:4] == bytes.fromhex("7e007d31")
    assert wire == xbee.encode_frame(xbee.TransmitRequest(1, 0, 0xFFFE, 0, 0, b"\0\0\0"))


def _rx(host: HostDriver, stream: bytes) -> tuple[list[str], str]:
    lines = host.ask("rx " + stream.hex())
    return lines[:-1], lines[-1]


def test_parses_the_reference_vectors(host: HostDriver) -> None:
    status_ap2 = bytes.fromhex("7E00078B017D5D8400000171")
    modem = bytes.fromhex("7E00028A066F")
    rx_ap1 = bytes.fromhex("7E0012900013A20087654321561401547844617461B9")
    rx_ap2 = b"\x7e" + xbee.escape(rx_ap1[1:])
    frames, stats = _rx(host, status_ap2 + modem + rx_ap2)
    assert frames == [
        "frame 139 017d84000001 status 1 32132 0 0 1",
        "frame 138 06 modem 6",
        "frame 144 0013a20087654321561401547844617461 rx 0013a20087654321 22036 1 547844617461",
    ]
    assert stats == "stats 0 0 0"


def test_receives_beacons_as_protocol_frames_them(host: HostDriver) -> None:
    beacon = encode(SyncBeacon(beacon_seq=513, gateway_time_ms=0x7E7D1113, node_id=3, flags=3))
    pkt = xbee.ReceivePacket(0x0013A20040522BAA, 0x7D84, 0x01, beacon)
    frames, stats = _rx(host, xbee.encode_frame(pkt, api_mode=2))
    assert frames == [
        f"frame 144 {pkt.frame_data()[1:].hex()} rx 0013a20040522baa 32132 1 {beacon.hex()}"
    ]
    assert stats == "stats 0 0 0"


def test_resyncs_after_garbage_a_bad_checksum_and_a_cut_frame(host: HostDriver) -> None:
    good = xbee.encode_frame(xbee.ModemStatus(2), api_mode=2)
    bad_checksum = good[:-1] + bytes(((good[-1] + 1) & 0xFF,))
    cut = xbee.encode_frame(xbee.ModemStatus(3), api_mode=2)[:-2]
    frames, stats = _rx(host, b"\x00\x11garbage" + bad_checksum + cut + good)
    assert frames == ["frame 138 02 modem 2"]
    assert stats == "stats 1 0 1"


def test_drops_oversize_frames_and_keeps_the_next(host: HostDriver) -> None:
    big = xbee.encode_frame(xbee.ReceivePacket(1, 2, 0, bytes(150)), api_mode=2)
    good = xbee.encode_frame(xbee.ModemStatus(0), api_mode=2)
    frames, stats = _rx(host, big + good)
    assert frames == ["frame 138 00 modem 0"]
    assert stats == "stats 0 1 0"


# --- PIXY ------------------------------------------------------------------------------
def _words(*ws: int) -> bytes:
    return b"".join(w.to_bytes(2, "big") for w in ws)


def _block_words(sig: int, x: int, y: int, w: int, h: int, angle: int | None = None) -> bytes:
    fields = [sig, x, y, w, h] + ([angle & 0xFFFF] if angle is not None else [])
    sync = 0xAA56 if angle is not None else 0xAA55
    return _words(sync, sum(fields) & 0xFFFF, *fields)


def test_pixy_reads_frames_blocks_and_colour_codes(host: HostDriver) -> None:
    stream = (
        _words(0, 0x1234, 0)  # idle and noise before the first frame start
        + _words(0xAA55)
        + _block_words(1, 160, 100, 30, 40)
        + _block_words(0o12, 20, 30, 5, 6, angle=-90)
        + _words(0, 0)
        + _words(0xAA55)
        + _block_words(2, 319, 199, 1, 1)
    )
    lines = host.ask("pixy " + stream.hex())
    assert lines == [
        "frame 2 0 1 160 100 30 40 0 10 20 30 5 6 -90",
        "frame 1 0 2 319 199 1 1 0",
        "errors 0 frames 2 type 1",
    ]


def test_pixy_keeps_three_blocks_and_counts_the_rest(host: HostDriver) -> None:
    stream = _words(0xAA55) + b"".join(_block_words(1, 10 * i, i, 3, 3) for i in range(1, 6))
    lines = host.ask("pixy " + (stream + _words(0, 0)).hex())
    assert lines == ["frame 3 2 1 10 1 3 3 0 1 20 2 3 3 0 1 30 3 3 3 0", "errors 0 frames 1 type 1"]


def test_pixy_discards_a_block_with_a_bad_checksum(host: HostDriver) -> None:
    bad = bytearray(_block_words(3, 50, 60, 7, 8))
    bad[3] ^= 0x01  # checksum word
    stream = _words(0xAA55) + bytes(bad) + _block_words(4, 1, 2, 3, 4) + _words(0)
    lines = host.ask("pixy " + stream.hex())
    assert lines == ["frame 1 0 4 1 2 3 4 0", "errors 1 frames 1 type 1"]


def test_pixy_back_to_back_frames_without_idle(host: HostDriver) -> None:
    # "aa55 aa55" where a checksum was due starts the next frame.
    stream = (
        _words(0xAA55) + _block_words(1, 1, 1, 1, 1) + _words(0xAA55) + _block_words(2, 2, 2, 2, 2)
    )
    lines = host.ask("pixy " + stream.hex())
    assert lines == ["frame 1 0 1 1 1 1 1 0", "frame 1 0 2 2 2 2 2 0", "errors 0 frames 2 type 1"]


def test_pixy_probes_for_a_pixy2_lose_no_cmucam5_frame(host: HostDriver) -> None:
    # Polled as the node polls (16 words a call), the client's first call sends getVersion in
    # place of two poll words; the CMUcam5's words read meanwhile still make the frame.
    stream = b"".join(
        _words(0xAA55) + _block_words(i, 10 * i, i, 3, 4) + _words(0, 0) for i in range(1, 4)
    )
    assert host.ask(f"pixy {stream.hex()} 16") == [
        "frame 1 0 1 10 1 3 4 0",
        "frame 1 0 2 20 2 3 4 0",
        "frame 1 0 3 30 3 3 4 0",
        "errors 0 frames 3 type 1",
    ]


def test_pixy_idle_cmucam5_is_not_recognised_until_a_frame_starts(host: HostDriver) -> None:
    # A lone sync word (or a Pixy2-like "af c1" in the stream) is no frame start.
    assert host.ask("pixy " + _words(0, 0xAA55, 0, 0xAFC1, 0x0F10, 0, 0).hex()) == [
        "errors 0 frames 0 type 0"
    ]


# --- Pixy2 (protocol.pixy plays the camera) ------------------------------------------------
VERSION = pixy.encode_pixy2_response(
    pixy.Pixy2Packet(
        pixy.PIXY2_TYPE_VERSION,
        pixy.encode_pixy2_version(pixy.Pixy2Version(0x2200, 3, 0, 18, "general")),
    )
)
BUSY = pixy.pixy2_error_response(pixy.PIXY2_RESULT_BUSY)


def _p2_frame(*blocks: Block) -> bytes:
    payload = pixy.encode_pixy2_blocks(list(blocks))
    return pixy.encode_pixy2_response(pixy.Pixy2Packet(pixy.PIXY2_TYPE_BLOCKS, payload))


def _pixy2(host: HostDriver, *answers: bytes) -> list[str]:
    """What the client did with these answers; the requests it keeps sending after the last
    answer (each unanswered) are left out, the summary line kept."""
    lines = host.ask("pixy2 " + " ".join(a.hex() or "-" for a in answers))
    *events, summary = lines
    while events and events[-1] == "req 20":
        events.pop()
    return [*events, summary]


def test_pixy2_is_detected_by_get_version_then_asked_for_blocks(host: HostDriver) -> None:
    f1 = _p2_frame(Block(1, 315, 207, 316, 208), Block(0o12, 5, 6, 7, 8, -180))
    lines = _pixy2(host, VERSION, f1, BUSY, _p2_frame())
    assert lines == [
        "req 0e",
        "req 20",
        "frame 2 0 1 315 207 316 208 0 10 5 6 7 8 -180",
        "req 20",
        "req 20",
        "frame 0 0",
        "errors 0 frames 2 busy 1 type 2",
    ]


def test_pixy2_that_is_still_booting_is_asked_again(host: HostDriver) -> None:
    # A Pixy2 answers getVersion "busy" until it has booted; then silence (no answer at all)
    # for a probe; the client probes every PROBE_PERIOD_MS until a version answer comes.
    lines = _pixy2(host, BUSY, b"", VERSION, _p2_frame(Block(3, 1, 2, 3, 4)))
    assert lines == [
        "req 0e",
        "req 0e",
        "req 0e",
        "req 20",
        "frame 1 0 3 1 2 3 4 0",
        "errors 0 frames 1 busy 1 type 2",
    ]


def test_pixy2_keeps_three_blocks_and_counts_the_rest(host: HostDriver) -> None:
    many = _p2_frame(*(Block(1, 10 * i, i, 3, 3) for i in range(1, 19)))  # 18 fill 252 bytes
    lines = _pixy2(host, VERSION, many)
    assert lines[:2] == ["req 0e", "req 20"]
    assert lines[2] == "frame 3 15 1 10 1 3 3 0 1 20 2 3 3 0 1 30 3 3 3 0"  # 15 of 15 dropped
    assert lines[-1] == "errors 0 frames 1 busy 0 type 2"


def test_pixy2_discards_bad_checksums_truncations_and_partial_blocks(host: HostDriver) -> None:
    good = _p2_frame(Block(2, 100, 50, 10, 12))
    bad_sum = bytearray(good)
    bad_sum[-3] ^= 0x01  # a payload byte: the checksum no longer matches
    truncated = good[:-5]  # then silence: cut short
    partial = pixy.encode_pixy2_response(
        pixy.Pixy2Packet(
            pixy.PIXY2_TYPE_BLOCKS, pixy.encode_pixy2_blocks([Block(1, 1, 1, 1, 1)])[:10]
        )
    )
    noise = b"\x00\x13\xaf\x00" + good  # bytes before the sync are skipped
    lines = _pixy2(host, VERSION, bytes(bad_sum), truncated, partial, noise)
    frames = [line for line in lines if line.startswith("frame")]
    assert frames == ["frame 1 0 2 100 50 10 12 0"]
    assert lines[-1] == "errors 3 frames 1 busy 0 type 2"


def test_pixy2_answers_do_not_count_before_a_pixy2_is_found(host: HostDriver) -> None:
    # A blocks answer to a getVersion probe is no version: the camera stays unknown, no frame.
    assert _pixy2(host, _p2_frame(Block(1, 1, 1, 1, 1)))[-1] == "errors 0 frames 0 busy 0 type 0"


# --- cameras lost and swapped (pixy.h) ----------------------------------------------------
_CMU_BLOCK = (1, 10, 10, 3, 4)
CMU_STREAM = _words(0xAA55, 0xAA55, sum(_CMU_BLOCK), *_CMU_BLOCK) + _words(
    *([0] * 12)
)  # one frame, then idle words, over and over
P2_FRAME = _p2_frame(Block(1, 5, 6, 7, 8))


def _swap(host: HostDriver, first: str, swap_ms: int, end_ms: int) -> list[tuple[int, int]]:
    """(camera type, ms) at each change of the client's camera type, then ('frames', n)."""
    lines = host.ask(
        f"swap {first} {swap_ms} {end_ms} {CMU_STREAM.hex()} {VERSION.hex()} {P2_FRAME.hex()}"
    )
    *changes, frames = lines
    assert frames.startswith("frames ") and int(frames.split()[1]) > 0
    return [(int(c.split()[1]), int(c.split()[2])) for c in changes]


LOST_MS = 25 * 10  # LOST_REQUESTS unanswered requests, ANSWER_MS each
QUIET_MS = 20 * 50  # QUIET_PERIODS probe periods without a frame


def test_camera_swaps_are_detected(host: HostDriver) -> None:
    # A Pixy2 swapped for a CMUcam5: given up after LOST_REQUESTS silent requests, then the
    # CMUcam5's next frame makes it one.
    (t2, at2), (t0, at0), (t1, at1) = _swap(host, "pixy2", 500, 2000)
    assert (t2, t0, t1) == (2, 0, 1)
    assert at2 < 60 and 500 + LOST_MS <= at0 <= 500 + LOST_MS + 30 and at1 - at0 < 20
    # A Pixy2 unplugged: type none, and it stays so.
    assert [t for t, _ in _swap(host, "unplug", 500, 2000)] == [2, 0]
    # A CMUcam5 swapped for a Pixy2: a CMUcam5 is not probed while it sends frames; after
    # QUIET_PERIODS without one the probes resume and the Pixy2 answers the next.
    (t1, at1), (t2, at2) = _swap(host, "cmucam5", 500, 2500)
    assert (t1, t2) == (1, 2)
    assert at1 < 10 and 500 + QUIET_MS <= at2 <= 500 + QUIET_MS + 60
    # A Pixy2 plugged in later is found by the boot probes (every PROBE_PERIOD_MS).
    ((t2, at2),) = _swap(host, "none", 500, 1000)
    assert t2 == 2 and 500 <= at2 <= 560


# --- clock (SPEC.md 5.1, 5.2) ------------------------------------------------------------
def _trunc_div(a: int, b: int) -> int:
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b > 0) else -q


def _s32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v >= 1 << 31 else v


class SpecClock:
    """SPEC.md 5.1/5.2 transcribed, as the oracle for the C++ NodeClock."""

    def __init__(self) -> None:
        self.pairs: list[tuple[int, int]] = []
        self.L = self.G = self.skew = 0
        self.synced = False

    def now(self, local: int) -> int:
        if not self.synced:
            return local
        d = _s32(local - self.L)
        return (self.G + d + _trunc_div(d * self.skew, 1_000_000)) & 0xFFFFFFFF

    def beacon(self, local: int, g: int, fine: bool, lat_valid: bool, lat: int) -> None:
        if not fine:
            self.L, self.G, self.skew, self.pairs, self.synced = local, g, 0, [], True
            return
        G = (g + (lat + 500) // 1000) & 0xFFFFFFFF if lat_valid else g
        if self.pairs and abs(_s32(G - self.now(local))) > 50:
            self.pairs, self.skew = [], 0
        self.pairs = [*self.pairs, (local, G)][-L.SKEW_PAIRS :]
        if len(self.pairs) >= 2:
            ln, gn = self.pairs[-1]
            dls = [_s32(li - ln) for li, _ in self.pairs]
            es = [_s32(_s32(gi - gn) - dl) for (_, gi), dl in zip(self.pairs, dls, strict=True)]
            den = sum(dl * dl for dl in dls)
            if den:
                skew = _trunc_div(
                    1_000_000 * sum(dl * e for dl, e in zip(dls, es, strict=True)), den
                )
                if abs(skew) > L.SKEW_LIMIT_PPM:
                    self.pairs = self.pairs[-1:]
                else:
                    self.skew = skew
        self.L, self.G = local, G
        self.synced = True


@FAST
@given(
    rate_ppm=st.integers(-8000, 8000),
    start_l=st.integers(0, 0xFFFFFFFF),
    offset=st.integers(0, 0xFFFFFFFF),
    steps=st.lists(
        st.tuples(
            st.integers(1, 12_000), st.integers(-60, 60), st.booleans(), st.integers(0, 9000)
        ),
        min_size=1,
        max_size=9,
    ),
    fine=st.booleans(),
)
def test_clock_matches_spec(
    host: HostDriver,
    rate_ppm: int,
    start_l: int,
    offset: int,
    steps: list[tuple[int, int, bool, int]],
    fine: bool,
) -> None:
    assert host.one("clock_reset") == "ok"
    spec = SpecClock()
    local = start_l
    elapsed = 0
    for gap, jitter, lat_valid, lat in steps:
        elapsed += gap
        local = (start_l + elapsed) & 0xFFFFFFFF  # millis() wraps; the clock must not care
        g = (offset + elapsed * 1_000_000 // (1_000_000 + rate_ppm) + jitter) & 0xFFFFFFFF
        spec.beacon(local, g, fine, lat_valid, lat)
        got = host.one(f"clock_beacon {local} {g} {int(fine)} {int(lat_valid)} {lat}")
        assert got == f"{spec.L} {spec.G} {spec.skew} {len(spec.pairs)}"
        for ahead in (0, 1, 499, 5000, 70_000):
            probe = (local + ahead) & 0xFFFFFFFF
            assert int(host.one(f"clock_now {probe}")) == spec.now(probe)


def test_clock_estimates_a_resonator_error(host: HostDriver) -> None:
    # A node 2000 ppm fast: its millis() gains 2 ms per gateway second.
    assert host.one("clock_reset") == "ok"
    for i in range(4):
        g = 10_000 + 5000 * i
        host.one(f"clock_beacon {i * 5010} {g} 1 0 0")
    _, _, skew, pairs = map(int, host.one("clock_beacon 20040 30000 1 0 0").split())
    assert (pairs, skew) == (4, -1996)  # -2000 / 1.002, truncated
    assert int(host.one("clock_now 25050")) == 30000 + 5010 - 9  # 5010 * -1996e-6 -> -9


# --- fine-mode interpolation (SPEC.md 5.3) --------------------------------------------------
def _spec_interp(
    prev: list[Block], tp: int, cur: list[Block], tn: int, k: int
) -> list[Block] | None:
    span = tn - tp
    if not prev or span <= 0 or span > L.INTERP_MAX_GAP_MS:
        return None
    out = []
    for n in cur:
        partners = [p for p in prev if p.signature == n.signature]
        if not partners:
            out.append(n)
            continue
        p = min(partners, key=lambda b: abs(n.x - b.x) + abs(n.y - b.y))
        h = span // 2
        nx, ny = (n.x - p.x) * (k - tp), (n.y - p.y) * (k - tp)
        x = p.x + _trunc_div(nx + h if nx >= 0 else nx - h, span)
        y = p.y + _trunc_div(ny + h if ny >= 0 else ny - h, span)
        out.append(Block(n.signature, x, y, n.width, n.height, n.angle))
    return out


def _interp_line(prev: list[Block], tp: int, cur: list[Block], tn: int, k: int) -> str:
    head = f"interp {tp} {tn} {k} {len(prev)}"
    return " ".join([head, *map(_block_args, prev), str(len(cur)), *map(_block_args, cur)])


@FAST
@given(
    prev=st.lists(blocks, max_size=3),
    cur=st.lists(blocks, max_size=3),
    tp=st.integers(0, 10_000),
    span=st.integers(-5, 60),
    part=st.integers(0, 60),
)
def test_interpolation_matches_spec(
    host: HostDriver, prev: list[Block], cur: list[Block], tp: int, span: int, part: int
) -> None:
    tn = tp + span
    k = tp + min(part, max(span, 0))
    want = _spec_interp(prev, tp, cur, tn, k)
    got = host.one(_interp_line(prev, tp, cur, tn, k))
    if want is None:
        assert got == "none"
    else:
        assert got == " ".join(["ok", *map(_block_args, want)])


def test_interpolation_equals_the_emulator_node_in_both_directions(host: HostDriver) -> None:
    # Every span and part the node can meet, and every motion of up to 64 px left, right, up
    # and down: the C++ gives exactly what gateway/emulator/node.py gives (which
    # tests/emulator/test_interpolation.py checks against exact rationals), negated motion
    # gives the negated offset, and the rounding cases the old `+ h` rule got wrong are hit.
    sigs = (1, 2, 3)
    base = (160, 100)
    moves = range(-64, 65)  # 129 moves, three blocks per line
    checked = old_rule_wrong = 0
    for span in range(1, L.INTERP_MAX_GAP_MS + 1):
        for part in range(span + 1):
            offsets: dict[int, int] = {}
            for i in range(0, len(moves), len(sigs)):
                ds = moves[i : i + len(sigs)]
                prev = [Block(s, *base, 5, 5, 0) for s in sigs]
                # x moves by d, y by the mirror motion -d: each block tests both at once.
                cur = [
                    Block(s, base[0] + d, base[1] - d, 6, 7, 8)
                    for s, d in zip(sigs, ds, strict=True)
                ]
                want = emulator_interpolate(prev, 1000, cur, 1000 + span, 1000 + part)
                assert want is not None
                got = host.one(_interp_line(prev, 1000, cur, 1000 + span, 1000 + part))
                assert got == " ".join(["ok", *map(_block_args, want)]), (span, part, ds)
                for d, b in zip(ds, want, strict=True):
                    assert b.y - base[1] == -(b.x - base[0])
                    offsets[d] = b.x - base[0]
                    old_rule_wrong += offsets[d] != _trunc_div(d * part + span // 2, span)
                checked += len(ds)
            assert all(offsets[-d] == -offsets[d] for d in moves)
    assert checked == len(moves) * sum(span + 1 for span in range(1, L.INTERP_MAX_GAP_MS + 1))
    assert old_rule_wrong > checked // 3  # nearly every leftward move with part > 0
