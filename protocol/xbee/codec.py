"""XBee API frame codec: checksum, AP=2 escaping, ``encode_frame`` and ``parse_frame_data``.

Wire format (Digi user guides)::

    7E | LEN_MSB LEN_LSB | frame data (type byte, fields...) | checksum

LEN counts the frame-data bytes only; the checksum is ``0xFF - (sum(frame data) & 0xFF)``
over unescaped bytes. In AP=2 (escaped) the length, frame data and checksum are escaped
(0x7E 0x7D 0x11 0x13 are sent as ``7D, b ^ 0x20``); the start delimiter never is.

The parsers are generated from each frame type's declaration (``protocol.xbee.frames``), one
per type, so the hot path is a few C calls: ``struct.unpack_from`` and the slot descriptors.
A known type whose frame data has the wrong size for its fields raises ``FrameError`` naming
the type, the field the data cuts into and its offset. Nothing here keeps state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields
from typing import Final

from protocol.xbee.frames import (
    FRAME_TYPES,
    FieldDecl,
    Frame,
    FrameError,
    FrameLayout,
    NodeIdentification,
    UnknownFrame,
)

__all__ = [
    "ESCAPE",
    "START_DELIMITER",
    "checksum",
    "encode_frame",
    "escape",
    "parse_frame_data",
    "unescape",
]

START_DELIMITER: Final = 0x7E
ESCAPE: Final = 0x7D
_XON: Final = 0x11
_XOFF: Final = 0x13
_ESCAPE_XOR: Final = 0x20

# zlib.adler32's low half is (1 + sum of the bytes) mod 65521: for at most 256 bytes
# (1 + 256 * 255 < 65521) that is 1 + the plain sum, computed in C at ~1 ns a byte where
# sum() over bytes takes ~4.5. Frames with LEN < 253 (LEN + 3 bytes summed) qualify.
_ADLER_MAX: Final = 253


def checksum(data: bytes) -> int:
    """Checksum of unescaped frame data: 0xFF - (sum & 0xFF)."""
    return 0xFF - (sum(data) & 0xFF)


_SPECIAL: Final = (bytes((ESCAPE,)), bytes((START_DELIMITER,)), bytes((_XON,)), bytes((_XOFF,)))
# Escape 0x7D first, so the 0x7D bytes introduced for the others are not escaped again.
_ESCAPED: Final = tuple(bytes((ESCAPE, b[0] ^ _ESCAPE_XOR)) for b in _SPECIAL)


def escape(data: bytes) -> bytes:
    """AP=2 escaping of length, frame data and checksum (not of the start delimiter)."""
    out = bytes(data)
    for plain, escaped in zip(_SPECIAL, _ESCAPED, strict=True):
        out = out.replace(plain, escaped)
    return out


def unescape(data: bytes) -> bytes:
    """Inverse of ``escape``: ``7D x`` becomes ``x ^ 0x20``; other bytes (0x7E too) pass.

    So ``unescape(encode_frame(f, 2)) == encode_frame(f, 1)``. Raises ValueError when the
    data ends with a lone 0x7D. One step per escape sequence, slices in between.
    """
    out = bytearray()
    pos = 0
    n = len(data)
    while True:
        k = data.find(ESCAPE, pos)
        if k < 0:
            out += data[pos:]
            return bytes(out)
        if k + 1 >= n:
            raise ValueError(f"lone escape byte 0x7D at offset {k} (end of data)")
        out += data[pos:k]
        out.append(data[k + 1] ^ _ESCAPE_XOR)
        pos = k + 2


def encode_frame(frame: Frame, api_mode: int = 2) -> bytes:
    """The complete frame: delimiter, length, frame data, checksum (escaped for AP=2)."""
    data = frame.frame_data()
    if len(data) > 0xFFFF:
        raise ValueError(f"frame data of {len(data)} bytes does not fit the 16-bit length")
    body = len(data).to_bytes(2, "big") + data + bytes((0xFF - (sum(data) & 0xFF),))
    if api_mode == 2:
        return b"\x7e" + escape(body)
    if api_mode == 1:
        return b"\x7e" + body
    raise ValueError(f"api_mode must be 1 or 2, got {api_mode!r}")


# --- parsing ------------------------------------------------------------------------------

_LAYOUTS: Final[dict[int, FrameLayout]] = {t.frame_type: t.layout for t in FRAME_TYPES}
_CLASSES: Final[dict[int, type]] = {t.frame_type: t for t in FRAME_TYPES}


def _too_short(
    lay: FrameLayout, decls: tuple[FieldDecl, ...], base: int, need: int, got: int
) -> FrameError:
    """Error naming the field that ``got`` bytes of frame data cut into (fields from ``base``)."""
    offset, name = decls[0].offset, decls[0].name
    for decl in decls:
        if base + decl.offset <= got:
            offset, name = decl.offset, decl.name
    return FrameError(
        f"{lay.name} (0x{lay.code:02X}) too short: field {name} at offset "
        f"{base + offset} needs {need} bytes of frame data, got {got}"
    )


def _too_long(lay: FrameLayout, size: int, got: int) -> FrameError:
    return FrameError(
        f"{lay.name} (0x{lay.code:02X}) too long: unexpected bytes at offset "
        f"{size}, frame data must be {size} bytes, got {got}"
    )


def _make_parser(lay: FrameLayout, framed: bool = False) -> Callable[[bytes], Frame]:
    """Parser of one fixed-fields (+ optional tail) frame type, generated from its layout.

    struct gives ints in range and bytes slices, so the field checks of ``__post_init__`` (and
    the ``object.__setattr__`` calls of a frozen dataclass's ``__init__``) would cost more than
    everything else in decoding a frame: the fields are set through the slots' descriptors
    instead, unrolled as dataclasses does with its generated ``__init__``. The result equals
    (==, hash) the checked constructor's. ``framed``: the input is LEN + frame data + checksum
    (the decoder's unescaped segment), which saves slicing the frame data out first.
    """
    cls = _CLASSES[lay.code]
    size = lay.head.size
    lo, trail = (2, 1) if framed else (0, 0)
    names_in_order = [f.name for f in fields(cls)]
    assert names_in_order == [f.name for f in lay.fields], lay.name
    count = len(lay.head_fields)
    values = [f"v{i}" for i in range(count)]
    namespace: dict[str, object] = {
        "new": object.__new__,
        "cls": cls,
        "unpack_from": lay.head.unpack_from,
        "too_short": _too_short,
        "too_long": _too_long,
        "lay": lay,
        "decls": lay.head_fields,
    }
    lines = [
        "def parse(data):",
        f"    got = len(data) - {lo + trail}",
        f"    if got < {size}:",
        f"        raise too_short(lay, decls, 0, {size}, got)",
    ]
    if lay.tail is None:
        lines += [f"    if got != {size}:", f"        raise too_long(lay, {size}, got)"]
    lines.append(f"    _, {', '.join(values)}, = unpack_from(data, {lo})")
    lines.append("    frame = new(cls)")
    for i, name in enumerate(names_in_order):
        namespace[f"set{i}"] = getattr(cls, name).__set__
        value = values[i] if i < count else f"data[{lo + size}:{'-1' if trail else ''}]"
        lines.append(f"    set{i}(frame, {value})")
    lines.append("    return frame")
    exec("\n".join(lines), namespace)
    parse = namespace["parse"]
    assert callable(parse)
    return parse


def _make_string_parser(lay: FrameLayout) -> Callable[[bytes], Frame]:
    """Parser of a frame type with a 0x00-terminated string between fixed fields (0x95)."""
    cls = _CLASSES[lay.code]
    head, after = lay.head, lay.after
    assert lay.string is not None
    string = lay.string

    def parse(data: bytes) -> Frame:
        n = head.size
        if len(data) < n:
            raise _too_short(lay, lay.head_fields, 0, n + 1 + after.size, len(data))
        end = data.find(0, n)
        if end < 0:
            raise FrameError(
                f"{lay.name} (0x{lay.code:02X}) too short: field {string.name} at offset {n} "
                f"has no terminating 0x00 in {len(data)} bytes of frame data"
            )
        size = end + 1 + after.size
        if len(data) < size:
            raise _too_short(lay, lay.after_fields, end + 1, size, len(data))
        if len(data) > size:
            raise _too_long(lay, size, len(data))
        text = data[n:end].decode("latin-1")
        frame: Frame = cls(*head.unpack_from(data)[1:], text, *after.unpack_from(data, end + 1))
        return frame

    return parse


def _parsers(framed: bool) -> dict[int, Callable[[bytes], Frame]]:
    out: dict[int, Callable[[bytes], Frame]] = {}
    for code, lay in _LAYOUTS.items():
        if lay.string is None:
            out[code] = _make_parser(lay, framed)
        elif framed:
            plain = _make_string_parser(lay)
            out[code] = lambda data, plain=plain: plain(data[2:-1])  # type: ignore[misc]
        else:
            out[code] = _make_string_parser(lay)
    return out


_PARSERS: Final = _parsers(framed=False)
# The same for LEN + frame data + checksum, as the AP=2 decoder holds a frame.
_FRAMED_PARSERS: Final = _parsers(framed=True)
assert NodeIdentification.frame_type in _PARSERS


def parse_frame_data(data: bytes) -> Frame:
    """Typed frame from unescaped frame data (type byte up to, not including, the checksum).

    Unknown types give ``UnknownFrame``. Raises ``FrameError`` when data is empty or a known
    type's data does not fit its fields (the message names the type, the field and the offset).
    """
    if not data:
        raise FrameError("empty frame data: no frame type byte at offset 0")
    data = bytes(data)
    parse = _PARSERS.get(data[0])
    if parse is None:
        return UnknownFrame(data[0], data[1:])
    return parse(data)
