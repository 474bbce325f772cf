"""decode's errors name the wire field that is wrong and its byte offset; decode raises only
DecodeError, whatever the payload; gateway time wraps at 2**32 inside a report (SPEC.md)."""

from __future__ import annotations

import random
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import layout as L
from protocol.messages import (
    Block,
    DecodeError,
    DetectionReport,
    KeyFrame,
    _decode_detection,
    _decode_detection_checked,
    crc16,
    decode,
    encode,
)


def _sealed(lay: L.Layout, tail: bytes = b"", /, **values: int) -> bytes:
    """A payload of `lay` with every field 0 (type and version as declared) but `values`."""
    fields = {f.name: 0 for f in lay.fields}
    fields.update(values)
    body = lay.struct().pack(*(fields[f.name] for f in lay.fields)) + tail
    return body + crc16(body).to_bytes(2, "big")


_SB = dict(type=L.MSG_SYNC_BEACON, version=1, node_id=1, keyframe_period_ms=500)
_SB_OK = dict(_SB, report_period_ms=1000, slot_length_ms=100, sync_period_ms=5000)
_NS = dict(type=L.MSG_NODE_STATUS, version=1)
_RR = dict(type=L.MSG_RANGING_REPORT, version=1, node_id=1, part=0x01)
_VR = dict(type=L.MSG_VISION_REPORT, version=1, node_id=1, part=0x01)
_DR = dict(type=L.MSG_DETECTION_REPORT, version=1, node_id=1)


@pytest.mark.parametrize(
    ("payload", "field", "offset"),
    [
        (_sealed(L.RANGING_HEADER, **{**_RR, "node_id": 0}), "node_id", 2),
        (_sealed(L.RANGING_HEADER, **{**_RR, "part": 0x22}), "part", 3),
        (_sealed(L.RANGING_HEADER, **{**_RR, "part": 0x00}), "part", 3),
        (
            _sealed(L.RANGING_HEADER, b"\x05\x00\x10\x00\x00\x10", **{**_RR, "count": 2}),
            "neighbour",
            10,
        ),
        (_sealed(L.VISION_HEADER, **{**_VR, "node_id": 255}), "node_id", 2),
        (_sealed(L.VISION_HEADER, **{**_VR, "flags": 1, "compass": 31417}), "compass", 7),
        (
            _sealed(L.VISION_HEADER, b"\x00\x10\x7f\xff", **{**_VR, "count": 1}),
            "bearing",
            12,
        ),
        (_sealed(L.SYNC_BEACON, **{**_SB_OK, "report_period_ms": 1500}), "report_period_ms", 12),
        (_sealed(L.SYNC_BEACON, **{**_SB_OK, "report_period_ms": 700}), "report_period_ms", 12),
        (_sealed(L.SYNC_BEACON, **{**_SB_OK, "slot_offset_ms": 1000}), "slot_offset_ms", 14),
        (_sealed(L.SYNC_BEACON, **{**_SB_OK, "sync_period_ms": 0}), "sync_period_ms", 18),
        (_sealed(L.SYNC_BEACON, **{**_SB_OK, "slot_length_ms": 0}), "slot_length_ms", 16),
        (_sealed(L.SYNC_BEACON, **{**_SB_OK, "node_id": 0}), "node_id", 2),
        (_sealed(L.NODE_STATUS, **{**_NS, "node_id": 0}), "node_id", 2),
        (
            _sealed(L.DETECTION_HEADER, bytes(48), **{**_DR, "node_id": 255}),
            "node_id",
            2,
        ),
    ],
)
def test_range_errors_name_the_real_field_and_offset(
    payload: bytes, field: str, offset: int
) -> None:
    with pytest.raises(DecodeError) as info:
        decode(payload)
    assert (info.value.field, info.value.offset) == (field, offset), str(info.value)
    assert f"(field {field!r} at offset {offset})" in str(info.value)


_BOTH = L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID


@pytest.mark.parametrize("kf0", [0xFFFFFFFF, 0xFFFFFE0C + 1, 0xFFFFFF00, 0xFFFF0000 + 0xFFFF])
def test_a_report_whose_key_frames_cross_2_to_the_32_decodes(kf0: int) -> None:
    payload = _sealed(
        L.DETECTION_HEADER, bytes(48), **_DR, flags=_BOTH, kf0_time_ms=kf0, kf1_delta_ms=500
    )
    report = decode(payload)
    assert isinstance(report, DetectionReport)
    assert report.key_frames[0].time_ms == kf0
    assert report.key_frames[1].time_ms == (kf0 + 500) % 2**32
    assert encode(report) == payload


def test_key_frame_1_before_key_frame_0_is_refused_by_the_constructor() -> None:
    with pytest.raises(ValueError, match="key frame 1 must follow key frame 0") as info:
        DetectionReport(1, 0, 0, 0, _BOTH, (KeyFrame(1000), KeyFrame(999)))
    assert getattr(info.value, "field", None) == "key_frames"  # a FieldError
    wrapped = DetectionReport(1, 0, 0, 0, _BOTH, (KeyFrame(2**32 - 100), KeyFrame(400)))
    assert encode(wrapped)[18:20] == (500).to_bytes(2, "big")


_LAYOUTS = {
    L.MSG_DETECTION_REPORT: (L.DETECTION_HEADER, L.DETECTION_REPORT_SIZE),
    L.MSG_SYNC_BEACON: (L.SYNC_BEACON, L.SYNC_BEACON_SIZE),
    L.MSG_RANGING_REPORT: (L.RANGING_HEADER, None),
    L.MSG_VISION_REPORT: (L.VISION_HEADER, None),
    L.MSG_NODE_STATUS: (L.NODE_STATUS, L.NODE_STATUS_SIZE),
}


@settings(max_examples=400, derandomize=True)
@given(st.sampled_from(sorted(_LAYOUTS)), st.data())
def test_decode_of_any_sealed_payload_raises_only_decode_error(
    code: int, data: st.DataObject
) -> None:
    """Random field values with a valid CRC reach every check, not only the CRC's."""
    lay, size = _LAYOUTS[code]
    longest = L.MAX_RF_PAYLOAD - 2
    body_len = data.draw(st.integers(lay.size, longest)) if size is None else size - 2
    body = bytes((code, 1)) + data.draw(st.binary(min_size=body_len - 2, max_size=body_len - 2))
    if size is None and data.draw(st.booleans()):  # a count that agrees with the length
        entry = L.RANGING_ENTRY if code == L.MSG_RANGING_REPORT else L.VISION_ENTRY
        n = (body_len - lay.size) // entry.size
        body = body[: lay.size - 1] + bytes((n,)) + body[lay.size : lay.size + n * entry.size]
    payload = body + crc16(body).to_bytes(2, "big")
    try:
        message = decode(payload)
    except DecodeError:
        return
    assert decode(encode(message)) == message  # bits a message ignores (compass) may differ


def _outcome(decoder: Callable[[bytes], DetectionReport], payload: bytes) -> object:
    try:
        return decoder(payload)
    except DecodeError as exc:
        return ("DecodeError", str(exc), exc.field, exc.offset)


def test_fast_detection_decode_agrees_with_the_checked_decoder() -> None:
    """The one-struct decode path (values set without the constructors' checks) gives the
    checked decoder's report, or its very error, on valid reports and on reports with a few
    random bytes changed (CRC resealed, so every field check is reached); fixed seed."""
    rng = random.Random(20261217)
    agreed = decoded = 0
    for _ in range(3000):
        frames = []
        for _k in range(2):
            blocks = tuple(
                Block(
                    rng.choice([1, 2, 7, 10, 0o1234, 0o77777, 0xFFFF]),
                    rng.randrange(512),
                    rng.randrange(256),
                    rng.randrange(512),
                    rng.randrange(256),
                    rng.randrange(-512, 512),
                )
                for _ in range(rng.randrange(4))
            )
            frames.append(KeyFrame(0, blocks, rng.randrange(16)))
        t0 = rng.randrange(1 << 32)
        report = DetectionReport(
            node_id=rng.randrange(1, 255),
            seq=rng.randrange(1 << 16),
            beacon_seq=rng.randrange(1 << 16),
            beacon_local_ms=rng.randrange(1 << 32),
            flags=rng.randrange(256),
            key_frames=(
                KeyFrame(t0, frames[0].blocks, frames[0].dropped),
                KeyFrame((t0 + rng.randrange(1 << 16)) % (1 << 32), frames[1].blocks, 3),
            ),
            skew_ppm=rng.randrange(-(1 << 15), 1 << 15),
        )
        body = bytearray(encode(report)[:-2])
        for _m in range(rng.choice([0, 0, 1, 2, 3])):
            body[rng.randrange(2, len(body))] = rng.randrange(256)
        payload = bytes(body) + crc16(bytes(body)).to_bytes(2, "big")
        fast = _outcome(_decode_detection, payload)
        assert fast == _outcome(_decode_detection_checked, payload)
        if isinstance(fast, DetectionReport):
            decoded += 1
            assert hash(fast) == hash(_decode_detection_checked(payload))
            assert all(type(b) is Block for kf in fast.key_frames for b in kf.blocks)
        agreed += 1
    assert agreed == 3000
    assert 1500 < decoded < 3000  # both outcomes were exercised
