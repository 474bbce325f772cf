"""Application messages: exact layouts, round trips, and clear errors on bad payloads."""

from __future__ import annotations

import contextlib
import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import layout as L
from protocol.messages import (
    Block,
    DecodeError,
    DetectionReport,
    KeyFrame,
    NodeStatus,
    RangingEntry,
    RangingReport,
    SyncBeacon,
    UnknownMessage,
    VisionEntry,
    VisionReport,
    crc16,
    decode,
    encode,
)

BOTH = L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID


def _report(**kw: object) -> DetectionReport:
    args: dict[str, object] = dict(
        node_id=3,
        seq=7,
        beacon_seq=2,
        beacon_local_ms=123456,
        flags=BOTH | L.DR_FLAG_SYNCED,
        key_frames=(
            KeyFrame(1000, (Block(1, 100, 50, 20, 30), Block(10, 319, 199, 320, 200, -180))),
            KeyFrame(1500),
        ),
        skew_ppm=-1234,
    )
    args.update(kw)
    return DetectionReport(**args)  # type: ignore[arg-type]


def test_crc16_check_value() -> None:
    # CRC-16/CCITT-FALSE check value from the CRC catalogue.
    assert crc16(b"123456789") == 0x29B1


def _crc16_bitwise(data: bytes, crc: int = 0xFFFF) -> int:
    """The CRC's definition, bit by bit (poly 0x1021, MSB first), as the oracle."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def test_crc16_matches_the_bitwise_definition() -> None:
    rng = random.Random(7)
    for n in (0, 1, 2, 5, 70, 255):
        data = bytes(rng.randrange(256) for _ in range(n))
        start = rng.randrange(1 << 16)
        assert crc16(data) == _crc16_bitwise(data)
        assert crc16(data, start) == _crc16_bitwise(data, start)


def test_detection_report_is_72_bytes_with_exact_layout() -> None:
    raw = encode(_report())
    assert len(raw) == 72
    assert raw[:22] == bytes.fromhex("01 01 03 1a 0007 0002 0001e240 fb2e 000003e8 01f4 20 00")
    # Block 1 of key frame 0: signature 10, x=319 y=199 w=320 h=200 angle=-180.
    word = (319 << 39) | (199 << 31) | (320 << 22) | (200 << 14) | ((-180 & 0x3FF) << 4)
    assert raw[30:38] == (10).to_bytes(2, "big") + word.to_bytes(6, "big")
    assert raw[38:70] == bytes(32)  # unused slots of kf0 and all of kf1 are zero
    assert int.from_bytes(raw[70:], "big") == crc16(raw[:70])


def test_sync_beacon_layout() -> None:
    raw = encode(
        SyncBeacon(beacon_seq=0x0102, gateway_time_ms=0x0A0B0C0D, node_id=4, slot_offset_ms=300)
    )
    assert len(raw) == L.SYNC_BEACON_SIZE == 24
    assert raw[:22] == bytes.fromhex("02 01 04 00 0102 0a0b0c0d 01f4 03e8 012c 0064 1388 0000")


def test_derived_slot() -> None:
    beacon = SyncBeacon(beacon_seq=1, gateway_time_ms=0)
    assert [beacon.slot_for(n) for n in (1, 2, 10, 11)] == [0, 100, 900, 0]
    assert SyncBeacon(beacon_seq=1, gateway_time_ms=0, slot_offset_ms=250).slot_for(7) == 250


@pytest.mark.parametrize("cut", [0, 1, 2, 40, 71])
def test_truncated_report_names_length(cut: int) -> None:
    raw = encode(_report())
    with pytest.raises(DecodeError) as info:
        decode(raw[:cut])
    assert info.value.field in ("type", "length")
    assert str(cut) in str(info.value)


def test_crc_mismatch_names_crc_offset() -> None:
    raw = bytearray(encode(_report()))
    raw[10] ^= 0x40
    with pytest.raises(DecodeError) as info:
        decode(bytes(raw))
    assert (info.value.field, info.value.offset) == ("crc", 70)


def test_bad_block_count_is_reported_with_offset() -> None:
    raw = bytearray(encode(_report()))
    raw[20] = 0x41  # kf0 claims 4 blocks
    raw[70:] = crc16(bytes(raw[:70])).to_bytes(2, "big")
    with pytest.raises(DecodeError) as info:
        decode(bytes(raw))
    assert (info.value.field, info.value.offset) == ("counts", 20)


def test_garbage_in_unused_slot_is_rejected() -> None:
    raw = bytearray(encode(_report()))
    raw[50] = 1
    raw[70:] = crc16(bytes(raw[:70])).to_bytes(2, "big")
    with pytest.raises(DecodeError) as info:
        decode(bytes(raw))
    assert info.value.field == "blocks" and info.value.offset == 46


def test_unknown_type_and_newer_version_are_kept() -> None:
    assert decode(b"\x7f\x01abc") == UnknownMessage(0x7F, 1, b"\x7f\x01abc")
    newer = b"\x01\x02" + bytes(70)
    assert decode(newer) == UnknownMessage(1, 2, newer)
    assert encode(decode(newer)) == newer


def test_version_zero_is_an_error() -> None:
    with pytest.raises(DecodeError) as info:
        decode(b"\x01\x00" + bytes(70))
    assert info.value.field == "version"


def test_field_ranges_are_checked_on_construction() -> None:
    with pytest.raises(ValueError, match="x=512"):
        Block(1, 512, 0, 0, 0)
    with pytest.raises(ValueError, match="at most 3 blocks"):
        KeyFrame(0, tuple(Block(1, 0, 0, 1, 1) for _ in range(4)))
    with pytest.raises(ValueError, match="node_id"):
        _report(node_id=255)


# --- property tests -------------------------------------------------------------------
blocks = st.builds(
    Block,
    signature=st.integers(1, 0xFFFF),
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
        skew_ppm=draw(st.integers(-0x8000, 0x7FFF)),
    )


@given(reports())
def test_detection_report_round_trip(report: DetectionReport) -> None:
    raw = encode(report)
    assert len(raw) == 72
    assert decode(raw) == report


@given(
    st.builds(
        SyncBeacon,
        beacon_seq=st.integers(0, 0xFFFF),
        gateway_time_ms=st.integers(0, 0xFFFFFFFF),
        node_id=st.integers(1, 255),
        flags=st.integers(0, 3),
        slot_offset_ms=st.integers(0, 999) | st.just(L.SB_SLOT_DERIVE),
        slot_length_ms=st.integers(1, 1000),
        sync_period_ms=st.integers(1, 0xFFFF),
        latency_us=st.integers(0, 0xFFFF),
    )
)
def test_sync_beacon_round_trip(beacon: SyncBeacon) -> None:
    assert decode(encode(beacon)) == beacon


@given(
    st.builds(
        RangingReport,
        node_id=st.integers(1, 254),
        seq=st.integers(0, 0xFFFF),
        entries=st.lists(
            st.builds(RangingEntry, st.integers(1, 254), st.integers(0, 0xFFFF)), max_size=25
        ).map(tuple),
    )
)
def test_ranging_round_trip(report: RangingReport) -> None:
    raw = encode(report)
    assert len(raw) == 9 + 3 * len(report.entries) <= L.MAX_RF_PAYLOAD
    assert decode(raw) == report


@given(
    st.builds(
        VisionReport,
        node_id=st.integers(1, 254),
        seq=st.integers(0, 0xFFFF),
        entries=st.lists(
            st.builds(VisionEntry, st.integers(0, 0xFFFF), st.integers(-31416, 31416)), max_size=18
        ).map(tuple),
        compass=st.none() | st.integers(-31416, 31416),
    )
)
def test_vision_round_trip(report: VisionReport) -> None:
    raw = encode(report)
    assert len(raw) == 12 + 4 * len(report.entries) <= L.MAX_RF_PAYLOAD
    assert decode(raw) == report


def test_node_status_round_trip_and_size() -> None:
    status = NodeStatus(
        9, 3, L.DR_FLAG_PIXY_OK, 1, 2, 123456, 812, L.PIXY_CMUCAM5, 0x08, 5, 1, 7, 2, 65535
    )
    raw = encode(status)
    assert len(raw) == L.NODE_STATUS_SIZE == 28
    assert decode(raw) == status


@given(st.binary(max_size=100))
def test_decode_never_raises_anything_but_decode_error(data: bytes) -> None:
    with contextlib.suppress(DecodeError):
        decode(data)
