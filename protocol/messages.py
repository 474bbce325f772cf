"""Application messages carried in the RF data of XBee frames.

`encode(message) -> bytes` and `decode(payload) -> message` are exact inverses for every
message that validates. Byte layouts come from `protocol.layout` and are documented in
SPEC.md; every message starts with a type byte and a version byte and ends with a
CRC-16/CCITT-FALSE over all bytes before it.

`decode` raises `DecodeError` for malformed input (wrong length, bad CRC, a field out of
range); its message names the field and the byte offset. A payload of a type this
gateway does not know, or of a newer version, decodes to `UnknownMessage`, which keeps
its bytes, so a newer node never makes an older gateway fail.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, TypeVar

from protocol import layout as L

__all__ = [
    "Block",
    "DecodeError",
    "DetectionReport",
    "KeyFrame",
    "Message",
    "NodeStatus",
    "RangingEntry",
    "RangingReport",
    "SyncBeacon",
    "UnknownMessage",
    "VisionEntry",
    "VisionReport",
    "crc16",
    "decode",
    "encode",
]


class DecodeError(ValueError):
    """A payload that cannot be decoded; says which field at which byte offset."""

    def __init__(self, message: str, *, field: str, offset: int) -> None:
        super().__init__(f"{message} (field {field!r} at offset {offset})")
        self.field = field
        self.offset = offset


# --- CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0, check 0x29B1
def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE: Final = _crc_table()


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of `data` (crc16(b"123456789") == 0x29B1)."""
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFF00) ^ table[(crc >> 8) ^ b]
    return crc


def _seal(body: bytes) -> bytes:
    return body + crc16(body).to_bytes(2, "big")


def _check_range(name: str, value: int, lo: int, hi: int) -> None:
    if not lo <= value <= hi:
        raise ValueError(f"{name}={value} is outside {lo}..{hi}")


# --- DetectionReport ------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Block:
    """One PIXY detection: signature and bounding box in camera pixels (CMUcam5: x 0..319,
    y 0..199; Pixy2: x 0..315, y 0..207; the wire allows up to 511 and 255)."""

    signature: int
    x: int
    y: int
    width: int
    height: int
    angle: int = 0  # degrees, colour-code blocks only

    def __post_init__(self) -> None:
        _check_range("signature", self.signature, 1, 0xFFFF)
        _check_range("x", self.x, 0, 511)
        _check_range("y", self.y, 0, 255)
        _check_range("width", self.width, 0, 511)
        _check_range("height", self.height, 0, 255)
        _check_range("angle", self.angle, -512, 511)

    @property
    def is_color_code(self) -> bool:
        return self.signature > 7


@dataclass(frozen=True, slots=True)
class KeyFrame:
    """The blocks a node saw at one key-frame instant, stamped in gateway time (ms)."""

    time_ms: int
    blocks: tuple[Block, ...] = ()
    dropped: int = 0  # blocks seen but not sent (saturates at 15 on the wire)

    def __post_init__(self) -> None:
        _check_range("time_ms", self.time_ms, 0, 0xFFFFFFFF)
        if len(self.blocks) > L.BLOCKS_PER_KEYFRAME:
            raise ValueError(
                f"a key frame holds at most {L.BLOCKS_PER_KEYFRAME} blocks, got {len(self.blocks)}"
            )
        _check_range("dropped", self.dropped, 0, 15)


@dataclass(frozen=True, slots=True)
class DetectionReport:
    """Two key frames from one node, 72 bytes on the wire (SPEC.md section 3)."""

    node_id: int
    seq: int
    beacon_seq: int
    beacon_local_ms: int
    flags: int
    key_frames: tuple[KeyFrame, KeyFrame]
    skew_ppm: int = 0

    message_type = L.MSG_DETECTION_REPORT

    def __post_init__(self) -> None:
        _check_range("node_id", self.node_id, 1, 254)
        _check_range("seq", self.seq, 0, 0xFFFF)
        _check_range("beacon_seq", self.beacon_seq, 0, 0xFFFF)
        _check_range("beacon_local_ms", self.beacon_local_ms, 0, 0xFFFFFFFF)
        _check_range("flags", self.flags, 0, 0xFF)
        _check_range("skew_ppm", self.skew_ppm, -0x8000, 0x7FFF)
        if len(self.key_frames) != L.KEYFRAMES_PER_REPORT:
            raise ValueError(f"a report holds exactly 2 key frames, got {len(self.key_frames)}")
        delta = self.key_frames[1].time_ms - self.key_frames[0].time_ms
        if (
            self.flags & L.DR_FLAG_KF1_VALID
            and self.flags & L.DR_FLAG_KF0_VALID
            and not 0 <= delta <= 0xFFFF
        ):
            raise ValueError(f"key frame 1 must follow key frame 0 by 0..65535 ms, got {delta}")

    @property
    def valid_key_frames(self) -> tuple[KeyFrame, ...]:
        """The key frames the node actually sampled (flag bits KF0_VALID / KF1_VALID)."""
        out = []
        if self.flags & L.DR_FLAG_KF0_VALID:
            out.append(self.key_frames[0])
        if self.flags & L.DR_FLAG_KF1_VALID:
            out.append(self.key_frames[1])
        return tuple(out)


_DR_HEADER: Final = L.DETECTION_HEADER.struct()
_BLOCK: Final = L.BLOCK.struct()
_BLOCKS_OFF: Final = L.DETECTION_BLOCKS_OFFSET
_EMPTY_BLOCK: Final = bytes(L.BLOCK_SIZE)


def _pack_block(b: Block) -> bytes:
    word = (b.x << 39) | (b.y << 31) | (b.width << 22) | (b.height << 14) | ((b.angle & 0x3FF) << 4)
    return _BLOCK.pack(b.signature, word >> 32, word & 0xFFFFFFFF)


def _unpack_block(buf: bytes, off: int) -> Block:
    sig, hi, lo = _BLOCK.unpack_from(buf, off)
    if sig == 0:
        raise DecodeError(
            "block signature is 0 in a used block slot", field="signature", offset=off
        )
    word = (hi << 32) | lo
    angle = (word >> 4) & 0x3FF
    if angle >= 0x200:
        angle -= 0x400
    if word & 0xF:
        raise DecodeError(
            "reserved bits of a block are not zero", field="reserved", offset=off + L.BLOCK_SIZE - 1
        )
    return Block(
        sig,
        (word >> 39) & 0x1FF,
        (word >> 31) & 0xFF,
        (word >> 22) & 0x1FF,
        (word >> 14) & 0xFF,
        angle,
    )


def _encode_detection(m: DetectionReport) -> bytes:
    kf0, kf1 = m.key_frames
    delta = (kf1.time_ms - kf0.time_ms) & 0xFFFF
    header = _DR_HEADER.pack(
        L.MSG_DETECTION_REPORT,
        L.VERSION,
        m.node_id,
        m.flags,
        m.seq,
        m.beacon_seq,
        m.beacon_local_ms,
        m.skew_ppm,
        kf0.time_ms,
        delta,
        (len(kf0.blocks) << 4) | len(kf1.blocks),
        (kf0.dropped << 4) | kf1.dropped,
    )
    parts = [header]
    for kf in m.key_frames:
        parts.extend(_pack_block(b) for b in kf.blocks)
        parts.extend([_EMPTY_BLOCK] * (L.BLOCKS_PER_KEYFRAME - len(kf.blocks)))
    return _seal(b"".join(parts))


def _decode_detection(p: bytes) -> DetectionReport:
    _expect_size(p, L.DETECTION_REPORT_SIZE, "DetectionReport")
    (_, _, node_id, flags, seq, beacon_seq, beacon_local, skew, t0, delta, counts, dropped) = (
        _DR_HEADER.unpack_from(p, 0)
    )
    if node_id in (0, 255):
        raise DecodeError(f"node id {node_id} is reserved", field="node_id", offset=2)
    offs = L.DETECTION_HEADER.offsets()
    frames = []
    for k, (n, d, t) in enumerate(
        ((counts >> 4, dropped >> 4, t0), (counts & 0xF, dropped & 0xF, (t0 + delta) & 0xFFFFFFFF))
    ):
        if n > L.BLOCKS_PER_KEYFRAME:
            raise DecodeError(
                f"key frame {k} claims {n} blocks, at most {L.BLOCKS_PER_KEYFRAME} fit",
                field="counts",
                offset=offs["counts"],
            )
        base = _BLOCKS_OFF + k * L.BLOCKS_PER_KEYFRAME * L.BLOCK_SIZE
        blocks = tuple(_unpack_block(p, base + i * L.BLOCK_SIZE) for i in range(n))
        for i in range(n, L.BLOCKS_PER_KEYFRAME):
            off = base + i * L.BLOCK_SIZE
            if p[off : off + L.BLOCK_SIZE] != _EMPTY_BLOCK:
                raise DecodeError(
                    f"unused block slot {i} of key frame {k} is not zero",
                    field="blocks",
                    offset=off,
                )
        frames.append(KeyFrame(t, blocks, d))
    return DetectionReport(
        node_id, seq, beacon_seq, beacon_local, flags, (frames[0], frames[1]), skew
    )


# --- SyncBeacon -------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SyncBeacon:
    """Gateway time and the schedule, sent to each node every sync period (SPEC.md section 4)."""

    beacon_seq: int
    gateway_time_ms: int
    node_id: int = L.SB_NODE_BROADCAST
    flags: int = 0
    keyframe_period_ms: int = L.DEFAULT_KEYFRAME_PERIOD_MS
    report_period_ms: int = L.DEFAULT_REPORT_PERIOD_MS
    slot_offset_ms: int = L.SB_SLOT_DERIVE
    slot_length_ms: int = L.DEFAULT_SLOT_LENGTH_MS
    sync_period_ms: int = L.DEFAULT_SYNC_PERIOD_MS
    latency_us: int = 0

    message_type = L.MSG_SYNC_BEACON

    def __post_init__(self) -> None:
        _check_range("beacon_seq", self.beacon_seq, 0, 0xFFFF)
        _check_range("gateway_time_ms", self.gateway_time_ms, 0, 0xFFFFFFFF)
        _check_range("node_id", self.node_id, 1, 255)
        _check_range("flags", self.flags, 0, 0xFF)
        _check_range("keyframe_period_ms", self.keyframe_period_ms, 1, 0xFFFF)
        _check_range("report_period_ms", self.report_period_ms, 1, 0xFFFF)
        if self.report_period_ms % self.keyframe_period_ms:
            raise ValueError("report_period_ms must be a multiple of keyframe_period_ms")
        if self.report_period_ms // self.keyframe_period_ms != L.KEYFRAMES_PER_REPORT:
            raise ValueError("a report period must hold exactly two key-frame periods")
        _check_range("slot_offset_ms", self.slot_offset_ms, 0, 0xFFFF)
        _check_range("slot_length_ms", self.slot_length_ms, 1, 0xFFFF)
        if self.slot_offset_ms != L.SB_SLOT_DERIVE and self.slot_offset_ms >= self.report_period_ms:
            raise ValueError("slot_offset_ms must lie inside the report period")
        _check_range("sync_period_ms", self.sync_period_ms, 1, 0xFFFF)
        _check_range("latency_us", self.latency_us, 0, 0xFFFF)

    def slot_for(self, node_id: int) -> int:
        """The slot offset (ms) node `node_id` uses, deriving it when the beacon says so."""
        if self.slot_offset_ms != L.SB_SLOT_DERIVE:
            return self.slot_offset_ms
        slots = max(1, self.report_period_ms // self.slot_length_ms)
        return ((node_id - 1) % slots) * self.slot_length_ms


_SB: Final = L.SYNC_BEACON.struct()


def _encode_beacon(m: SyncBeacon) -> bytes:
    return _seal(
        _SB.pack(
            L.MSG_SYNC_BEACON,
            L.VERSION,
            m.node_id,
            m.flags,
            m.beacon_seq,
            m.gateway_time_ms,
            m.keyframe_period_ms,
            m.report_period_ms,
            m.slot_offset_ms,
            m.slot_length_ms,
            m.sync_period_ms,
            m.latency_us,
        )
    )


def _decode_beacon(p: bytes) -> SyncBeacon:
    _expect_size(p, L.SYNC_BEACON_SIZE, "SyncBeacon")
    fields = _SB.unpack_from(p, 0)[2:]
    return _construct(SyncBeacon, L.SYNC_BEACON, fields, skip=2)


# --- RangingReport / VisionReport ---------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RangingEntry:
    neighbour: int
    distance_mm: int

    def __post_init__(self) -> None:
        _check_range("neighbour", self.neighbour, 1, 254)
        _check_range("distance_mm", self.distance_mm, 0, 0xFFFF)


@dataclass(frozen=True, slots=True)
class RangingReport:
    """TDoA distances from one node to its radio neighbours (for the node map)."""

    node_id: int
    seq: int
    entries: tuple[RangingEntry, ...]
    part: int = 0
    parts: int = 1

    message_type = L.MSG_RANGING_REPORT

    def __post_init__(self) -> None:
        _check_range("node_id", self.node_id, 1, 254)
        _check_range("seq", self.seq, 0, 0xFFFF)
        _check_parts(self.part, self.parts)
        if len(self.entries) > L.RANGING_MAX_ENTRIES:
            raise ValueError(f"at most {L.RANGING_MAX_ENTRIES} ranging entries fit in one frame")


@dataclass(frozen=True, slots=True)
class VisionEntry:
    range_mm: int
    bearing: int  # 1e-4 rad, counter-clockwise in the node's own frame

    def __post_init__(self) -> None:
        _check_range("range_mm", self.range_mm, 0, 0xFFFF)
        _check_range("bearing", self.bearing, -31416, 31416)


@dataclass(frozen=True, slots=True)
class VisionReport:
    """Range and bearing of unidentified nodes the camera sees, and an optional compass."""

    node_id: int
    seq: int
    entries: tuple[VisionEntry, ...]
    compass: int | None = None  # 1e-4 rad
    part: int = 0
    parts: int = 1

    message_type = L.MSG_VISION_REPORT

    def __post_init__(self) -> None:
        _check_range("node_id", self.node_id, 1, 254)
        _check_range("seq", self.seq, 0, 0xFFFF)
        _check_parts(self.part, self.parts)
        if self.compass is not None:
            _check_range("compass", self.compass, -31416, 31416)
        if len(self.entries) > L.VISION_MAX_ENTRIES:
            raise ValueError(f"at most {L.VISION_MAX_ENTRIES} vision entries fit in one frame")


def _check_parts(part: int, parts: int) -> None:
    _check_range("parts", parts, 1, 15)
    _check_range("part", part, 0, parts - 1)


_RR: Final = L.RANGING_HEADER.struct()
_RR_ENTRY: Final = L.RANGING_ENTRY.struct()
_VR: Final = L.VISION_HEADER.struct()
_VR_ENTRY: Final = L.VISION_ENTRY.struct()


def _encode_ranging(m: RangingReport) -> bytes:
    head = _RR.pack(
        L.MSG_RANGING_REPORT, L.VERSION, m.node_id, (m.part << 4) | m.parts, m.seq, len(m.entries)
    )
    return _seal(head + b"".join(_RR_ENTRY.pack(e.neighbour, e.distance_mm) for e in m.entries))


def _decode_ranging(p: bytes) -> RangingReport:
    _expect_at_least(p, L.RANGING_HEADER.size + L.CRC_SIZE, "RangingReport")
    _, _, node_id, part, seq, count = _RR.unpack_from(p, 0)
    _expect_size(
        p, L.RANGING_HEADER.size + count * L.RANGING_ENTRY.size + L.CRC_SIZE, "RangingReport"
    )
    entries = []
    for i in range(count):
        off = L.RANGING_HEADER.size + i * L.RANGING_ENTRY.size
        nb, dist = _RR_ENTRY.unpack_from(p, off)
        entries.append(_build(RangingEntry, (nb, dist), "neighbour", off))
    return _build(RangingReport, (node_id, seq, tuple(entries), part >> 4, part & 0xF), "part", 3)


def _encode_vision(m: VisionReport) -> bytes:
    flags = L.VR_FLAG_COMPASS if m.compass is not None else 0
    head = _VR.pack(
        L.MSG_VISION_REPORT,
        L.VERSION,
        m.node_id,
        (m.part << 4) | m.parts,
        m.seq,
        flags,
        m.compass or 0,
        len(m.entries),
    )
    return _seal(head + b"".join(_VR_ENTRY.pack(e.range_mm, e.bearing) for e in m.entries))


def _decode_vision(p: bytes) -> VisionReport:
    _expect_at_least(p, L.VISION_HEADER.size + L.CRC_SIZE, "VisionReport")
    _, _, node_id, part, seq, flags, compass, count = _VR.unpack_from(p, 0)
    _expect_size(p, L.VISION_HEADER.size + count * L.VISION_ENTRY.size + L.CRC_SIZE, "VisionReport")
    entries = []
    for i in range(count):
        off = L.VISION_HEADER.size + i * L.VISION_ENTRY.size
        rng, bearing = _VR_ENTRY.unpack_from(p, off)
        entries.append(_build(VisionEntry, (rng, bearing), "bearing", off + 2))
    heading = compass if flags & L.VR_FLAG_COMPASS else None
    return _build(
        VisionReport, (node_id, seq, tuple(entries), heading, part >> 4, part & 0xF), "part", 3
    )


# --- NodeStatus ---------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class NodeStatus:
    """Health of a node: sent at boot and every STATUS_PERIOD_MS (SPEC.md section 3.5)."""

    node_id: int
    seq: int
    flags: int
    fw_major: int
    fw_minor: int
    uptime_ms: int
    free_ram: int
    pixy_type: int
    reset_cause: int
    reports_sent: int = 0
    tx_failures: int = 0
    beacons_received: int = 0
    pixy_errors: int = 0
    pixy_frames: int = 0

    message_type = L.MSG_NODE_STATUS

    def __post_init__(self) -> None:
        _check_range("node_id", self.node_id, 1, 254)
        for name, spec in zip(_NS_FIELD_NAMES, L.NODE_STATUS.fields[4:], strict=True):
            hi = (1 << (8 * spec.size)) - 1
            _check_range(name, getattr(self, name), 0, hi)
        _check_range("flags", self.flags, 0, 0xFF)


_NS: Final = L.NODE_STATUS.struct()
_NS_FIELD_NAMES: Final = tuple(f.name for f in L.NODE_STATUS.fields[4:])


def _encode_status(m: NodeStatus) -> bytes:
    rest = [getattr(m, n) for n in _NS_FIELD_NAMES]
    return _seal(_NS.pack(L.MSG_NODE_STATUS, L.VERSION, m.node_id, m.flags, *rest))


def _decode_status(p: bytes) -> NodeStatus:
    _expect_size(p, L.NODE_STATUS_SIZE, "NodeStatus")
    values = _NS.unpack_from(p, 0)
    node_id, flags = values[2], values[3]
    kwargs = dict(zip(_NS_FIELD_NAMES, values[4:], strict=True))
    try:
        return NodeStatus(node_id=node_id, flags=flags, **kwargs)
    except ValueError as exc:
        raise DecodeError(str(exc), field="node_id", offset=2) from None


# --- unknown ------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class UnknownMessage:
    """A payload of a type or version this gateway does not know; the bytes are kept."""

    message_type: int
    version: int
    payload: bytes


Message = DetectionReport | SyncBeacon | RangingReport | VisionReport | NodeStatus | UnknownMessage


# --- helpers --------------------------------------------------------------------------------
def _expect_size(p: bytes, size: int, what: str) -> None:
    if len(p) != size:
        raise DecodeError(
            f"{what} must be {size} bytes, got {len(p)}",
            field="length",
            offset=min(len(p), size),
        )
    got = int.from_bytes(p[-2:], "big")
    want = crc16(p[:-2])
    if got != want:
        raise DecodeError(
            f"{what} CRC mismatch: payload says 0x{got:04X}, bytes give 0x{want:04X}",
            field="crc",
            offset=size - 2,
        )


def _expect_at_least(p: bytes, size: int, what: str) -> None:
    if len(p) < size:
        raise DecodeError(
            f"{what} needs at least {size} bytes, got {len(p)}", field="length", offset=len(p)
        )


_T = TypeVar("_T")


def _build(cls: type[_T], args: tuple[object, ...], field: str, offset: int) -> _T:
    try:
        return cls(*args)
    except ValueError as exc:
        raise DecodeError(str(exc), field=field, offset=offset) from None


def _construct(
    cls: type[SyncBeacon], lay: L.Layout, values: tuple[int, ...], skip: int
) -> SyncBeacon:
    names = [f.name for f in lay.fields[skip:]]
    offs = lay.offsets()
    kwargs = dict(zip(names, values, strict=True))
    try:
        return cls(**kwargs)
    except ValueError as exc:
        bad = next((n for n in names if n in str(exc)), names[0])
        raise DecodeError(str(exc), field=bad, offset=offs[bad]) from None


_ENCODERS: Final[dict[type, Callable[[Any], bytes]]] = {
    DetectionReport: _encode_detection,
    SyncBeacon: _encode_beacon,
    RangingReport: _encode_ranging,
    VisionReport: _encode_vision,
    NodeStatus: _encode_status,
}
_DECODERS: Final[dict[int, Callable[[bytes], Message]]] = {
    L.MSG_DETECTION_REPORT: _decode_detection,
    L.MSG_SYNC_BEACON: _decode_beacon,
    L.MSG_RANGING_REPORT: _decode_ranging,
    L.MSG_VISION_REPORT: _decode_vision,
    L.MSG_NODE_STATUS: _decode_status,
}


def encode(message: Message) -> bytes:
    """The RF-data bytes of `message` (SPEC.md)."""
    if isinstance(message, UnknownMessage):
        return message.payload
    encoder = _ENCODERS.get(type(message))
    if encoder is None:
        raise TypeError(f"cannot encode {type(message).__name__}")
    return encoder(message)


def decode(payload: bytes) -> Message:
    """Decode RF data; raises DecodeError for malformed payloads of known types."""
    if len(payload) < 2:
        raise DecodeError(
            f"a message needs a type and a version byte, got {len(payload)} bytes",
            field="type",
            offset=len(payload),
        )
    payload = bytes(payload)
    mtype, version = payload[0], payload[1]
    decoder = _DECODERS.get(mtype)
    if decoder is None or version > L.VERSION:
        return UnknownMessage(mtype, version, payload)
    if version == 0:
        raise DecodeError("version 0 is not a valid layout version", field="version", offset=1)
    return decoder(payload)
