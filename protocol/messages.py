"""Application messages carried in the RF data of XBee frames.

`encode(message) -> bytes` and `decode(payload) -> message` are exact inverses for every
message that validates. Byte layouts are declared once in `protocol.layout` (each field with
its struct code, range and meaning) and documented in SPEC.md; every message starts with a
type byte and a version byte and ends with a CRC-16/CCITT-FALSE over all bytes before it.

The classes here are frozen, slotted dataclasses whose constructors check every field
against the range its layout declares (`@checked`): a field out of range, or a rule
between fields broken, raises `FieldError` (a ValueError) naming the field.

`decode` raises only `DecodeError` for malformed input (wrong length, bad CRC, a field out of
range, a broken rule); it names the wire field and its byte offset. A payload of a type this
gateway does not know, or of a newer version, decodes to `UnknownMessage`, which keeps its
bytes, so a newer node never makes an older gateway fail.

Adding a message type (four files besides tests and the generated header):
1. `protocol/layout.py`: its type code `MSG_*`, its `Layout` (fields with code, range, doc)
   and size constants; the C header (`python -m protocol.gen_header`) follows from them.
2. here: the class (`@dataclass(frozen=True, slots=True)` over `@checked(L.ITS_LAYOUT)`), its
   codec (`_Flat` when the class's fields are exactly the layout's, else an encode and a
   decode function), one line in `_CODECS`, the `Message` union and `__all__`.
3. `protocol/SPEC.md`: its byte table (tests/protocol/test_spec_tables.py checks it name by
   name and offset by offset against the layout).
4. the gateway code that consumes it (`gateway/core/pipeline.py`).
"""

from __future__ import annotations

import binascii
import struct
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import fields as _fields
from operator import attrgetter
from typing import Any, Final, TypeVar

from protocol import layout as L

__all__ = [
    "Block",
    "DecodeError",
    "DetectionReport",
    "FieldError",
    "KeyFrame",
    "Message",
    "NodeStatus",
    "RangingEntry",
    "RangingReport",
    "SyncBeacon",
    "UnknownMessage",
    "VisionEntry",
    "VisionReport",
    "checked",
    "crc16",
    "decode",
    "encode",
    "unchecked",
]


class DecodeError(ValueError):
    """A payload that cannot be decoded; says which field at which byte offset."""

    def __init__(self, message: str, *, field: str, offset: int) -> None:
        super().__init__(f"{message} (field {field!r} at offset {offset})")
        self.field = field
        self.offset = offset


class FieldError(ValueError):
    """A message field out of its declared range, or a rule between fields broken.

    `field` names the class's field; `decode` turns it into a DecodeError at the wire field.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


# --- CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0, check 0x29B1.
# binascii.crc_hqx is that CRC (the XMODEM polynomial, unreflected) from a given start
# value, in C: a report's CRC costs well under a microsecond instead of a Python loop.
def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of `data` (crc16(b"123456789") == 0x29B1)."""
    return binascii.crc_hqx(data, crc)


def _seal(body: bytes) -> bytes:
    return body + crc16(body).to_bytes(2, "big")


# --- checks derived from the layouts --------------------------------------------------------
_T = TypeVar("_T")
_Source = L.Layout | L.BitField | tuple[L.BitField, ...]


def checked(*sources: _Source, **aliases: str) -> Callable[[type[_T]], type[_T]]:
    """Give a class (under ``@dataclass``) a ``__post_init__`` derived from its layouts.

    Every field whose name (or ``aliases[name]``) a source declares is checked against that
    declaration's range (the first source that declares it wins); a field that is None is
    optional and not checked. Then the class's own ``_check(self)``, if it has one, checks the
    rules between fields. Both raise FieldError naming the field.
    """
    ranges: dict[str, tuple[int, int]] = {}
    for source in sources:
        if isinstance(source, L.Layout):
            items: tuple[L.FieldSpec | L.BitField, ...] = source.fields
        elif isinstance(source, L.BitField):
            items = (source,)
        else:
            items = source
        for item in items:
            ranges.setdefault(item.name, item.range)

    def decorate(cls: type[_T]) -> type[_T]:
        plan = tuple(
            (name, *ranges[aliases.get(name, name)])
            for name in cls.__annotations__
            if aliases.get(name, name) in ranges
        )
        extra: Callable[[Any], None] | None = getattr(cls, "_check", None)

        def __post_init__(self: object) -> None:
            for name, lo, hi in plan:
                value = getattr(self, name)
                if value is not None and not lo <= value <= hi:
                    raise FieldError(name, f"{name}={value} is outside {lo}..{hi}")
            if extra is not None:
                extra(self)

        cls.__post_init__ = __post_init__  # type: ignore[attr-defined]
        return cls

    return decorate


def _build(
    cls: Callable[..., _T], locate: Callable[[str], tuple[str, int]], *args: Any, **kw: Any
) -> _T:
    """``cls(*args, **kw)`` for decode: a FieldError becomes a DecodeError at the wire field
    ``locate(field)`` gives (name and byte offset)."""
    try:
        return cls(*args, **kw)
    except FieldError as exc:
        field, offset = locate(exc.field)
        raise DecodeError(str(exc), field=field, offset=offset) from None


def _at(lay: L.Layout, base: int = 0, **wire: str) -> Callable[[str], tuple[str, int]]:
    """locate() for a class whose fields are named as in `lay` (or as `wire` maps them),
    which starts at byte `base` of the payload."""
    offsets = lay.offsets()

    def locate(field: str) -> tuple[str, int]:
        name = wire.get(field, field)
        return name, base + offsets[name]

    return locate


class _Named:
    """A layout packed and unpacked by field name, never by position."""

    __slots__ = ("names", "size", "struct")

    def __init__(self, lay: L.Layout) -> None:
        self.names = tuple(f.name for f in lay.fields)
        self.struct = lay.struct()
        self.size = lay.size

    def pack(self, **values: int) -> bytes:
        return self.struct.pack(*(values[n] for n in self.names))

    def unpack(self, p: bytes, offset: int = 0) -> dict[str, int]:
        return dict(zip(self.names, self.struct.unpack_from(p, offset), strict=True))


# --- DetectionReport ------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
@checked(L.BLOCK, L.BLOCK_BITS)
class Block:
    """One PIXY detection: signature and bounding box in camera pixels (CMUcam5: x 0..319,
    y 0..199; Pixy2: x 0..315, y 0..207; the wire allows up to 511 and 255)."""

    signature: int
    x: int
    y: int
    width: int
    height: int
    angle: int = 0  # degrees, colour-code blocks only

    @property
    def is_color_code(self) -> bool:
        return self.signature > 7


@dataclass(frozen=True, slots=True)
@checked(L.DROPPED, L.DETECTION_HEADER, time_ms="kf0_time_ms")
class KeyFrame:
    """The blocks a node saw at one key-frame instant, stamped in gateway time (ms)."""

    time_ms: int
    blocks: tuple[Block, ...] = ()
    dropped: int = 0  # blocks seen but not sent (saturates at 15 on the wire)

    def _check(self) -> None:
        if len(self.blocks) > L.BLOCKS_PER_KEYFRAME:
            raise FieldError(
                "blocks",
                f"a key frame holds at most {L.BLOCKS_PER_KEYFRAME} blocks, got {len(self.blocks)}",
            )


_U32: Final = 1 << 32


@dataclass(frozen=True, slots=True)
@checked(L.DETECTION_HEADER)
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

    def _check(self) -> None:
        if len(self.key_frames) != L.KEYFRAMES_PER_REPORT:
            raise FieldError(
                "key_frames", f"a report holds exactly 2 key frames, got {len(self.key_frames)}"
            )
        both = L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID
        # Gateway time wraps at 2**32 (SPEC.md, conventions): the delta is taken modulo 2**32.
        delta = (self.key_frames[1].time_ms - self.key_frames[0].time_ms) % _U32
        if self.flags & both == both and delta > 0xFFFF:
            raise FieldError(
                "key_frames",
                "key frame 1 must follow key frame 0 by 0..65535 ms (modulo 2**32), got "
                f"{self.key_frames[0].time_ms} and {self.key_frames[1].time_ms}",
            )

    @property
    def valid_key_frames(self) -> tuple[KeyFrame, ...]:
        """The key frames the node actually sampled (flag bits KF0_VALID / KF1_VALID)."""
        out = []
        if self.flags & L.DR_FLAG_KF0_VALID:
            out.append(self.key_frames[0])
        if self.flags & L.DR_FLAG_KF1_VALID:
            out.append(self.key_frames[1])
        return tuple(out)


_DR_HEADER: Final = _Named(L.DETECTION_HEADER)
_DR_OFFSETS: Final = L.DETECTION_HEADER.offsets()
_BLOCK: Final = _Named(L.BLOCK)
_BLOCKS_OFF: Final = L.DETECTION_BLOCKS_OFFSET
_EMPTY_BLOCK: Final = bytes(L.BLOCK_SIZE)
_EMPTY_SLOTS: Final = bytes(L.BLOCK_SIZE * L.BLOCKS_PER_KEYFRAME)
# A block's struct unpacked by position, once per block on the hot decode path: the order is
# checked here against the layout's names, so it is still by name.
assert _BLOCK.names == ("signature", "packed_hi", "packed_lo"), _BLOCK.names
_BLOCK_UNPACK: Final = _BLOCK.struct.unpack_from
_BIT_SHIFTS: Final = {
    f.name: 48 - sum(g.bits for g in L.BLOCK_BITS[: i + 1]) for i, f in enumerate(L.BLOCK_BITS)
}
_SX, _SY, _SW, _SH, _SA = (_BIT_SHIFTS[n] for n in ("x", "y", "width", "height", "angle"))
_ANGLE_BITS: Final = next(f.bits for f in L.BLOCK_BITS if f.name == "angle")
_ANGLE_MASK: Final = (1 << _ANGLE_BITS) - 1
_RESERVED_MASK: Final = (1 << _SA) - 1


def _pack_block(b: Block) -> bytes:
    word = (
        (b.x << _SX)
        | (b.y << _SY)
        | (b.width << _SW)
        | (b.height << _SH)
        | ((b.angle & _ANGLE_MASK) << _SA)
    )
    return _BLOCK.pack(signature=b.signature, packed_hi=word >> 32, packed_lo=word & 0xFFFFFFFF)


def _unpack_block(buf: bytes, off: int) -> Block:
    sig, hi, lo = _BLOCK_UNPACK(buf, off)
    if sig == 0:
        raise DecodeError(
            "block signature is 0 in a used block slot", field="signature", offset=off
        )
    word = (hi << 32) | lo
    angle = (word >> _SA) & _ANGLE_MASK
    if angle >= 1 << (_ANGLE_BITS - 1):
        angle -= 1 << _ANGLE_BITS
    if word & _RESERVED_MASK:
        raise DecodeError(
            "reserved bits of a block are not zero", field="reserved", offset=off + L.BLOCK_SIZE - 1
        )
    return Block(
        sig,
        (word >> _SX) & 0x1FF,
        (word >> _SY) & 0xFF,
        (word >> _SW) & 0x1FF,
        (word >> _SH) & 0xFF,
        angle,
    )


def _encode_detection(m: DetectionReport) -> bytes:
    kf0, kf1 = m.key_frames
    delta = (kf1.time_ms - kf0.time_ms) & 0xFFFF
    header = _DR_HEADER.pack(
        type=L.MSG_DETECTION_REPORT,
        version=L.VERSION,
        node_id=m.node_id,
        flags=m.flags,
        seq=m.seq,
        beacon_seq=m.beacon_seq,
        beacon_local_ms=m.beacon_local_ms,
        skew_ppm=m.skew_ppm,
        kf0_time_ms=kf0.time_ms,
        kf1_delta_ms=delta,
        counts=(len(kf0.blocks) << 4) | len(kf1.blocks),
        dropped=(kf0.dropped << 4) | kf1.dropped,
    )
    parts = [header]
    for kf in m.key_frames:
        parts.extend(_pack_block(b) for b in kf.blocks)
        parts.extend([_EMPTY_BLOCK] * (L.BLOCKS_PER_KEYFRAME - len(kf.blocks)))
    return _seal(b"".join(parts))


# Where a KeyFrame's fields are on the wire, for key frame 0 and key frame 1.
_KF_WIRE: Final = (
    _at(L.DETECTION_HEADER, time_ms="kf0_time_ms", blocks="counts"),
    _at(L.DETECTION_HEADER, time_ms="kf1_delta_ms", blocks="counts"),
)
_DR_WIRE: Final = _at(L.DETECTION_HEADER, key_frames="kf1_delta_ms")


def _decode_detection_checked(p: bytes) -> DetectionReport:
    """The reference decoder: every field through the checked constructors, so every
    error is raised with its message; `_decode_detection` falls back to it on any doubt."""
    _expect_size(p, L.DETECTION_REPORT_SIZE, "DetectionReport")
    h = _DR_HEADER.unpack(p)
    t0, counts, dropped = h["kf0_time_ms"], h["counts"], h["dropped"]
    frames = []
    for k, (n, d, t) in enumerate(
        (
            (counts >> 4, dropped >> 4, t0),
            (counts & 0xF, dropped & 0xF, (t0 + h["kf1_delta_ms"]) % _U32),
        )
    ):
        if n > L.BLOCKS_PER_KEYFRAME:
            raise DecodeError(
                f"key frame {k} claims {n} blocks, at most {L.BLOCKS_PER_KEYFRAME} fit",
                field="counts",
                offset=_DR_OFFSETS["counts"],
            )
        base = _BLOCKS_OFF + k * L.BLOCKS_PER_KEYFRAME * L.BLOCK_SIZE
        blocks = tuple([_unpack_block(p, base + i * L.BLOCK_SIZE) for i in range(n)])
        unused = p[base + n * L.BLOCK_SIZE : base + L.BLOCKS_PER_KEYFRAME * L.BLOCK_SIZE]
        if unused != _EMPTY_SLOTS[n * L.BLOCK_SIZE :]:  # some unused slot is not zero: which
            for i in range(n, L.BLOCKS_PER_KEYFRAME):
                off = base + i * L.BLOCK_SIZE
                if p[off : off + L.BLOCK_SIZE] != _EMPTY_BLOCK:
                    raise DecodeError(
                        f"unused block slot {i} of key frame {k} is not zero",
                        field="blocks",
                        offset=off,
                    )
        frames.append(_build(KeyFrame, _KF_WIRE[k], t, blocks, d))
    return _build(
        DetectionReport,
        _DR_WIRE,
        node_id=h["node_id"],
        seq=h["seq"],
        beacon_seq=h["beacon_seq"],
        beacon_local_ms=h["beacon_local_ms"],
        flags=h["flags"],
        key_frames=(frames[0], frames[1]),
        skew_ppm=h["skew_ppm"],
    )


def unchecked(cls: type[_T]) -> Callable[..., _T]:
    """``cls(*values)`` for a frozen, slotted dataclass without its ``__init__``: the fields
    are set through the slots' descriptors (as protocol.xbee.codec's parsers do), so neither
    ``object.__setattr__`` nor the ``@checked`` ``__post_init__`` runs. Only for values the
    caller has proven in range; the result equals (==, hash) the checked constructor's. For
    any frozen, slotted dataclass without ``__post_init__`` (the gateway's per-key-frame
    views and groups) it is the same object, made at about half the cost."""
    names = [f.name for f in _fields(cls)]  # type: ignore[arg-type]
    namespace: dict[str, object] = {"new": object.__new__, "cls": cls}
    lines = [f"def make({', '.join(names)}):", "    obj = new(cls)"]
    for i, name in enumerate(names):
        namespace[f"set{i}"] = getattr(cls, name).__set__
        lines.append(f"    set{i}(obj, {name})")
    lines.append("    return obj")
    exec("\n".join(lines), namespace)
    make = namespace["make"]
    assert callable(make)
    return make


# The fast path decodes a whole report with one struct: the header, then the six block slots
# (key frame 0's three, then key frame 1's), then the CRC. What the struct cannot guarantee
# is checked here; every other field's declared range is all its code can hold (asserted),
# and the packed bit fields are masked to exactly their width.
_DR_STRUCT: Final = struct.Struct(
    L.DETECTION_HEADER.fmt
    + L.BLOCK.fmt[1:] * (L.KEYFRAMES_PER_REPORT * L.BLOCKS_PER_KEYFRAME)
    + "H"  # the CRC
)
assert _DR_STRUCT.size == L.DETECTION_REPORT_SIZE
_DR_UNPACK: Final = _DR_STRUCT.unpack_from
assert struct.calcsize(L.BLOCK.fmt) == L.BLOCK_SIZE and L.CRC_SIZE == 2
_SLOT_VALUES: Final = 3 * L.BLOCKS_PER_KEYFRAME  # values of one key frame's block slots
_NO_BLOCKS: Final = (0,) * _SLOT_VALUES
assert _DR_HEADER.names == (
    "type",
    "version",
    "node_id",
    "flags",
    "seq",
    "beacon_seq",
    "beacon_local_ms",
    "skew_ppm",
    "kf0_time_ms",
    "kf1_delta_ms",
    "counts",
    "dropped",
), _DR_HEADER.names
_NODE_LO, _NODE_HI = L.DETECTION_HEADER.field("node_id").range
assert L.DETECTION_HEADER.field("counts").range == (0, 0x33)  # follows from both nibbles <= 3
assert L.BLOCKS_PER_KEYFRAME == 3
assert all(
    f.range == L.FieldSpec(f.name, f.code, "").range
    for f in L.DETECTION_HEADER.fields
    if f.name not in ("type", "version", "node_id", "counts")
)
assert L.BLOCK.field("signature").range == (1, 0xFFFF)
assert L.DROPPED.range == (0, 15)
assert [(f.name, f.range) for f in L.BLOCK_BITS[:4]] == [
    ("x", (0, 0x1FF)),
    ("y", (0, 0xFF)),
    ("width", (0, 0x1FF)),
    ("height", (0, 0xFF)),
]
assert L.BLOCK_BITS[4].range == (-(1 << (_ANGLE_BITS - 1)), (1 << (_ANGLE_BITS - 1)) - 1)
_NEW_BLOCK: Final = unchecked(Block)
_NEW_KEY_FRAME: Final = unchecked(KeyFrame)
_NEW_REPORT: Final = unchecked(DetectionReport)
_ANGLE_SIGN: Final = 1 << (_ANGLE_BITS - 1)
_ANGLE_WRAP: Final = 1 << _ANGLE_BITS


def _fast_blocks(v: tuple[int, ...], first: int, n: int) -> tuple[Block, ...] | None:
    """The n used blocks of the slots from ``v[first]`` (three values a slot); None when a
    used slot has signature 0 or reserved bits set, or an unused slot is not all zero."""
    end = first + 3 * n
    if v[end : first + _SLOT_VALUES] != _NO_BLOCKS[3 * n :]:
        return None
    blocks = []
    for i in range(first, end, 3):
        sig, hi, lo = v[i], v[i + 1], v[i + 2]
        if sig == 0 or lo & _RESERVED_MASK:
            return None
        word = (hi << 32) | lo
        angle = (word >> _SA) & _ANGLE_MASK
        if angle >= _ANGLE_SIGN:
            angle -= _ANGLE_WRAP
        blocks.append(
            _NEW_BLOCK(
                sig,
                (word >> _SX) & 0x1FF,
                (word >> _SY) & 0xFF,
                (word >> _SW) & 0x1FF,
                (word >> _SH) & 0xFF,
                angle,
            )
        )
    return tuple(blocks)


def _decode_detection(p: bytes) -> DetectionReport:
    """A DetectionReport from its 72 bytes: one struct unpack, the checks the struct does not
    make, the values set without re-checking; anything out of the ordinary (a wrong size or
    CRC, a field out of range, a bad slot) is decoded again by `_decode_detection_checked`,
    which raises the DecodeError that names it. Equal (==) to the checked decoder's result."""
    if len(p) != L.DETECTION_REPORT_SIZE:
        return _decode_detection_checked(p)
    v = _DR_UNPACK(p)
    counts, dropped = v[10], v[11]
    n0, n1 = counts >> 4, counts & 0xF
    if (
        n0 > 3
        or n1 > 3
        or not _NODE_LO <= v[2] <= _NODE_HI
        or binascii.crc_hqx(p[:-2], 0xFFFF) != v[-1]  # crc16
    ):
        return _decode_detection_checked(p)
    b0 = _fast_blocks(v, 12, n0)
    b1 = _fast_blocks(v, 12 + _SLOT_VALUES, n1)
    if b0 is None or b1 is None:
        return _decode_detection_checked(p)
    t0 = v[8]
    return _NEW_REPORT(
        v[2],
        v[4],
        v[5],
        v[6],
        v[3],
        (
            _NEW_KEY_FRAME(t0, b0, dropped >> 4),
            _NEW_KEY_FRAME((t0 + v[9]) % _U32, b1, dropped & 0xF),
        ),
        v[7],
    )


# --- SyncBeacon -------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
@checked(L.SYNC_BEACON)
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

    def _check(self) -> None:
        if self.report_period_ms % self.keyframe_period_ms:
            raise FieldError(
                "report_period_ms", "report_period_ms must be a multiple of keyframe_period_ms"
            )
        if self.report_period_ms // self.keyframe_period_ms != L.KEYFRAMES_PER_REPORT:
            raise FieldError(
                "report_period_ms", "a report period must hold exactly two key-frame periods"
            )
        if self.slot_offset_ms != L.SB_SLOT_DERIVE and self.slot_offset_ms >= self.report_period_ms:
            raise FieldError("slot_offset_ms", "slot_offset_ms must lie inside the report period")

    def slot_for(self, node_id: int) -> int:
        """The slot offset (ms) node `node_id` uses, deriving it when the beacon says so."""
        return L.slot_for(node_id, self.slot_offset_ms, self.slot_length_ms, self.report_period_ms)


# --- RangingReport / VisionReport ---------------------------------------------------------
@dataclass(frozen=True, slots=True)
@checked(L.RANGING_ENTRY)
class RangingEntry:
    neighbour: int
    distance_mm: int


def _check_parts(part: int, parts: int) -> None:
    if not 1 <= parts <= 15:
        raise FieldError("parts", f"parts={parts} is outside 1..15")
    if not 0 <= part <= parts - 1:
        raise FieldError("part", f"part={part} is outside 0..{parts - 1}")


@dataclass(frozen=True, slots=True)
@checked(L.RANGING_HEADER)
class RangingReport:
    """TDoA distances from one node to its radio neighbours (for the node map)."""

    node_id: int
    seq: int
    entries: tuple[RangingEntry, ...]
    part: int = 0
    parts: int = 1

    message_type = L.MSG_RANGING_REPORT

    def _check(self) -> None:
        _check_parts(self.part, self.parts)
        if len(self.entries) > L.RANGING_MAX_ENTRIES:
            raise FieldError(
                "entries", f"at most {L.RANGING_MAX_ENTRIES} ranging entries fit in one frame"
            )


@dataclass(frozen=True, slots=True)
@checked(L.VISION_ENTRY)
class VisionEntry:
    range_mm: int
    bearing: int  # 1e-4 rad, counter-clockwise in the node's own frame


@dataclass(frozen=True, slots=True)
@checked(L.VISION_HEADER)
class VisionReport:
    """Range and bearing of unidentified nodes the camera sees, and an optional compass."""

    node_id: int
    seq: int
    entries: tuple[VisionEntry, ...]
    compass: int | None = None  # 1e-4 rad
    part: int = 0
    parts: int = 1

    message_type = L.MSG_VISION_REPORT

    def _check(self) -> None:
        _check_parts(self.part, self.parts)
        if len(self.entries) > L.VISION_MAX_ENTRIES:
            raise FieldError(
                "entries", f"at most {L.VISION_MAX_ENTRIES} vision entries fit in one frame"
            )


_RR: Final = _Named(L.RANGING_HEADER)
_RR_ENTRY: Final = _Named(L.RANGING_ENTRY)
_VR: Final = _Named(L.VISION_HEADER)
_VR_ENTRY: Final = _Named(L.VISION_ENTRY)
_RR_WIRE: Final = _at(L.RANGING_HEADER, parts="part", entries="count")
_VR_WIRE: Final = _at(L.VISION_HEADER, parts="part", entries="count")


def _encode_ranging(m: RangingReport) -> bytes:
    head = _RR.pack(
        type=L.MSG_RANGING_REPORT,
        version=L.VERSION,
        node_id=m.node_id,
        part=(m.part << 4) | m.parts,
        seq=m.seq,
        count=len(m.entries),
    )
    entries = (_RR_ENTRY.pack(neighbour=e.neighbour, distance_mm=e.distance_mm) for e in m.entries)
    return _seal(head + b"".join(entries))


def _decode_ranging(p: bytes) -> RangingReport:
    _expect_at_least(p, L.RANGING_HEADER.size + L.CRC_SIZE, "RangingReport")
    h = _RR.unpack(p)
    count, part = h["count"], h["part"]
    _expect_size(
        p, L.RANGING_HEADER.size + count * L.RANGING_ENTRY.size + L.CRC_SIZE, "RangingReport"
    )
    entries = []
    for i in range(count):
        off = L.RANGING_HEADER.size + i * L.RANGING_ENTRY.size
        entries.append(_build(RangingEntry, _at(L.RANGING_ENTRY, off), **_RR_ENTRY.unpack(p, off)))
    return _build(
        RangingReport,
        _RR_WIRE,
        node_id=h["node_id"],
        seq=h["seq"],
        entries=tuple(entries),
        part=part >> 4,
        parts=part & 0xF,
    )


def _encode_vision(m: VisionReport) -> bytes:
    flags = L.VR_FLAG_COMPASS if m.compass is not None else 0
    head = _VR.pack(
        type=L.MSG_VISION_REPORT,
        version=L.VERSION,
        node_id=m.node_id,
        part=(m.part << 4) | m.parts,
        seq=m.seq,
        flags=flags,
        compass=m.compass or 0,
        count=len(m.entries),
    )
    entries = (_VR_ENTRY.pack(range_mm=e.range_mm, bearing=e.bearing) for e in m.entries)
    return _seal(head + b"".join(entries))


def _decode_vision(p: bytes) -> VisionReport:
    _expect_at_least(p, L.VISION_HEADER.size + L.CRC_SIZE, "VisionReport")
    h = _VR.unpack(p)
    count, part = h["count"], h["part"]
    _expect_size(p, L.VISION_HEADER.size + count * L.VISION_ENTRY.size + L.CRC_SIZE, "VisionReport")
    entries = []
    for i in range(count):
        off = L.VISION_HEADER.size + i * L.VISION_ENTRY.size
        entries.append(_build(VisionEntry, _at(L.VISION_ENTRY, off), **_VR_ENTRY.unpack(p, off)))
    return _build(
        VisionReport,
        _VR_WIRE,
        node_id=h["node_id"],
        seq=h["seq"],
        entries=tuple(entries),
        compass=h["compass"] if h["flags"] & L.VR_FLAG_COMPASS else None,
        part=part >> 4,
        parts=part & 0xF,
    )


# --- NodeStatus ---------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
@checked(L.NODE_STATUS)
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


# --- flat messages: every field of the class is one field of the layout, by name ------------
class _Flat:
    """Encoder and decoder of a message whose class fields are exactly its layout's fields
    after type and version (any order): packed and unpacked by name, never by position."""

    def __init__(self, cls: type[Any], lay: L.Layout, size: int) -> None:
        wire = tuple(f.name for f in lay.fields[2:])
        have = tuple(f.name for f in _fields(cls))
        if sorted(wire) != sorted(have):
            raise TypeError(f"{cls.__name__} fields {have} are not {lay.name}'s {wire}")
        self.cls, self.lay, self.size, self.names = cls, lay, size, wire
        self.code = cls.message_type
        self.get = attrgetter(*wire)
        self.named = _Named(lay)
        self.locate = _at(lay)

    def encode(self, m: Any) -> bytes:
        values = dict(zip(self.names, self.get(m), strict=True))
        return _seal(self.named.pack(type=self.code, version=L.VERSION, **values))

    def decode(self, p: bytes) -> Any:
        _expect_size(p, self.size, self.cls.__name__)
        values = self.named.unpack(p)
        del values["type"], values["version"]
        return _build(self.cls, self.locate, **values)


_SYNC_BEACON: Final = _Flat(SyncBeacon, L.SYNC_BEACON, L.SYNC_BEACON_SIZE)
_NODE_STATUS: Final = _Flat(NodeStatus, L.NODE_STATUS, L.NODE_STATUS_SIZE)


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


# One line per message type: its class, encoder and decoder.
_CODECS: Final[tuple[tuple[type[Any], Callable[[Any], bytes], Callable[[bytes], Message]], ...]] = (
    (DetectionReport, _encode_detection, _decode_detection),
    (SyncBeacon, _SYNC_BEACON.encode, _SYNC_BEACON.decode),
    (RangingReport, _encode_ranging, _decode_ranging),
    (VisionReport, _encode_vision, _decode_vision),
    (NodeStatus, _NODE_STATUS.encode, _NODE_STATUS.decode),
)
_ENCODERS: Final[dict[type, Callable[[Any], bytes]]] = {c: enc for c, enc, _ in _CODECS}
_DECODERS: Final[dict[int, Callable[[bytes], Message]]] = {
    c.message_type: dec for c, _, dec in _CODECS
}
assert len(_DECODERS) == len(_CODECS), "two message types share a type code"


def encode(message: Message) -> bytes:
    """The RF-data bytes of `message` (SPEC.md)."""
    if isinstance(message, UnknownMessage):
        return message.payload
    encoder = _ENCODERS.get(type(message))
    if encoder is None:
        raise TypeError(f"cannot encode {type(message).__name__}")
    return encoder(message)


def decode(payload: bytes) -> Message:
    """Decode RF data; raises DecodeError (only) for malformed payloads of known types."""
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
