"""XBee API frames (Zigbee / S2 / S2C / XBee 3): typed frames, encoder and a streaming decoder.

Sans-IO: nothing here reads a port, a clock or a file. Bytes go in, typed frames come out, and
typed frames go in, bytes come out (see ../shared/STYLE.md, h11).

Wire format (Digi user guides, ../shared/REFERENCE.md)::

    7E | LEN_MSB LEN_LSB | frame data (type byte, fields...) | checksum

LEN counts the frame-data bytes only; the checksum is ``0xFF - (sum(frame data) & 0xFF)``
over unescaped bytes. In AP=2 (escaped) the length, frame data and checksum are escaped
(0x7E 0x7D 0x11 0x13 are sent as ``7D, b ^ 0x20``); the start delimiter never is.

Frames
------
One frozen, slotted dataclass per frame type, each with a ``frame_type`` class constant and
``frame_data()`` (the unescaped bytes from the type byte up to, not including, the checksum).
Any other frame type decodes to ``UnknownFrame``, which keeps its bytes. A known type whose
frame data has the wrong size for its fields (too short; or extra bytes after a type that has
no variable-length tail) makes ``parse_frame_data`` raise ``FrameError``; the streaming
decoder instead counts it in ``stats.parse_errors`` and returns it as an ``UnknownFrame``, so
nothing that passed the checksum is dropped silently.

Streaming decoder: operations, guarantees, plan
-----------------------------------------------
``FrameDecoder.feed(chunk)`` takes any chunking of the byte stream (one byte at a time up to
whole files; escapes may be split across chunks) and returns the frames completed by it.
It never raises. A bad candidate (checksum error, impossible length 0 or > max_frame_length,
frame cut short by a new delimiter) is dropped and counted, and decoding resumes so the next
good frame is not lost. Every byte fed is accounted for exactly once::

    stats.bytes == stats.frame_bytes + stats.discarded_bytes + decoder.buffered

where ``frame_bytes`` are the wire bytes (escapes included) of frames returned.

Goal: fast on the good path, O(n) in the worst case, with n the number of bytes fed and a
constant that depends neither on the input nor on ``max_frame_length``.

AP=2 plan. An unescaped 0x7E only ever starts a frame, so each chunk is cut into segments at
0x7E with one ``bytes.split``. The good path takes a segment that holds exactly one whole,
canonically escaped frame: four ``bytes.replace`` unescape it, a length comparison proves the
escapes were canonical, ``zlib.adler32`` sums it, a generated parser per type unpacks it with
one ``struct.Struct``. Any other segment goes to the careful path, which unescapes it
incrementally (``find`` of 0x7D, slices, one step per escape, never per byte) into an
accumulator of at most LEN + 3 bytes, across chunks if need be; it ends when LEN + 3 bytes
are in (a frame: check and emit) or at the next 0x7E (truncated: drop); bytes after a
complete frame up to the next 0x7E are discarded. Each byte fed is touched by a constant
number of C-level operations (at most twice: good path tried, then careful path), so the
total is O(n), whatever the input.

AP=1 plan. 0x7E may appear inside a frame, so any 0x7E is a candidate start, and after a bad
candidate at offset s decoding resumes at s + 1 (a 0x7E inside the bad region may start a
good frame). The scan position only moves forward, so ``find`` passes each byte once. The
danger is the checksum: many 0x7E bytes with plausible lengths (``7E 00 7E 00 ...``) would
make every candidate sum up to max_frame_length bytes again, O(n * max_frame_length). So:
the first candidate after a good frame (the good path) sums its window with ``sum()``; once
a candidate has failed, prefix sums (``itertools.accumulate``) are extended over the
buffered bytes not yet covered and every further candidate is checked in O(1). A byte enters
at most one ``sum()`` window (a failing window is then covered by the prefix sums, a
succeeding one is consumed) and is accumulated at most once, so AP=1 is O(n) too. Waiting
for the rest of a frame costs O(1) per feed; the buffer never holds more than
max_frame_length + 3 bytes plus the last chunk.

Not measured: the worst case of AP=1 with prefix sums over very large chunks (memory is
one Python int per buffered byte while resynchronising). Benchmarks: ../bench/bench_xbee.py.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, fields
from enum import IntEnum
from itertools import accumulate
from typing import ClassVar, Final, TypeAlias
from zlib import adler32

__all__ = [
    "BROADCAST64",
    "COORDINATOR64",
    "ESCAPE",
    "START_DELIMITER",
    "UNKNOWN16",
    "AtCommand",
    "AtCommandQueue",
    "AtCommandResponse",
    "AtStatus",
    "DecoderStats",
    "DeliveryStatus",
    "DiscoveryStatus",
    "ExplicitAddressingCommand",
    "ExplicitRxIndicator",
    "Frame",
    "FrameDecoder",
    "FrameError",
    "ModemStatus",
    "ModemStatusCode",
    "NodeIdentification",
    "ReceiveOptions",
    "ReceivePacket",
    "RemoteAtCommand",
    "RemoteAtResponse",
    "TransmitOptions",
    "TransmitRequest",
    "TransmitStatus",
    "UnknownFrame",
    "checksum",
    "encode_frame",
    "escape",
    "next_frame_id",
    "parse_frame_data",
    "unescape",
]

START_DELIMITER: Final = 0x7E
ESCAPE: Final = 0x7D
_XON: Final = 0x11
_XOFF: Final = 0x13
_ESCAPE_XOR: Final = 0x20

BROADCAST64: Final = 0x000000000000FFFF
COORDINATOR64: Final = 0x0000000000000000
UNKNOWN16: Final = 0xFFFE


class DeliveryStatus(IntEnum):
    """0x8B delivery status (Zigbee user guide)."""

    SUCCESS = 0x00
    MAC_ACK_FAILURE = 0x01
    CCA_FAILURE = 0x02
    INVALID_DESTINATION_ENDPOINT = 0x15
    NETWORK_ACK_FAILURE = 0x21
    NOT_JOINED = 0x22
    SELF_ADDRESSED = 0x23
    ADDRESS_NOT_FOUND = 0x24
    ROUTE_NOT_FOUND = 0x25
    BROADCAST_SOURCE_FAILED = 0x26
    INVALID_BINDING_TABLE_INDEX = 0x2B
    RESOURCE_ERROR = 0x2C
    ATTEMPTED_BROADCAST_WITH_APS = 0x2D
    ATTEMPTED_UNICAST_WITH_APS_EE0 = 0x2E
    RESOURCE_ERROR_2 = 0x32
    PAYLOAD_TOO_LARGE = 0x74
    INDIRECT_MESSAGE_UNREQUESTED = 0x75


class DiscoveryStatus(IntEnum):
    """0x8B discovery status."""

    NO_DISCOVERY_OVERHEAD = 0x00
    ADDRESS_DISCOVERY = 0x01
    ROUTE_DISCOVERY = 0x02
    ADDRESS_AND_ROUTE = 0x03
    EXTENDED_TIMEOUT_DISCOVERY = 0x40


class ModemStatusCode(IntEnum):
    """0x8A modem status values."""

    HARDWARE_RESET = 0x00
    WATCHDOG_RESET = 0x01
    JOINED_NETWORK = 0x02
    DISASSOCIATED = 0x03
    COORDINATOR_STARTED = 0x06
    SECURITY_KEY_UPDATED = 0x07
    VOLTAGE_LIMIT_EXCEEDED = 0x0D
    CONFIGURATION_CHANGED_WHILE_JOINING = 0x11
    STACK_ERROR = 0x80


class AtStatus(IntEnum):
    """Status byte of 0x88 and 0x97 responses."""

    OK = 0x00
    ERROR = 0x01
    INVALID_COMMAND = 0x02
    INVALID_PARAMETER = 0x03
    TX_FAILURE = 0x04


class ReceiveOptions(IntEnum):
    """Bits of the receive options byte of 0x90, 0x91 and 0x95."""

    ACKNOWLEDGED = 0x01
    BROADCAST = 0x02
    APS_ENCRYPTED = 0x20
    FROM_END_DEVICE = 0x40


class TransmitOptions(IntEnum):
    """Bits of the transmit options byte of 0x10 and 0x11 (0x17 uses 0x02 = apply changes)."""

    DISABLE_RETRIES = 0x01
    APPLY_CHANGES = 0x02
    APS_ENCRYPTION = 0x20
    EXTENDED_TIMEOUT = 0x40


class FrameError(ValueError):
    """Frame data that cannot be a frame of its type; the message names type, field and offset."""


# --- field validation (shared by every frame's __post_init__) -----------------------------


def _check_uint(frame: object, name: str, value: int, bits: int) -> None:
    if not isinstance(value, int):
        raise ValueError(f"{type(frame).__name__}.{name} must be an int, got {value!r}")
    if not 0 <= value < (1 << bits):
        raise ValueError(
            f"{type(frame).__name__}.{name} must be in 0..{(1 << bits) - 1}, got {value}"
        )


def _check_bytes(frame: object, name: str, value: bytes, size: int | None = None) -> None:
    if type(value) is not bytes:
        if not isinstance(value, bytes | bytearray | memoryview):
            raise ValueError(f"{type(frame).__name__}.{name} must be bytes, got {value!r}")
        # Frozen frames must stay hashable and immutable: store a bytes copy.
        value = bytes(value)
        object.__setattr__(frame, name, value)
    if size is not None and len(value) != size:
        raise ValueError(
            f"{type(frame).__name__}.{name} must be {size} bytes, got {len(value)} ({value!r})"
        )


# Header layouts: type byte plus fixed fields; a variable-length tail (data, parameter) follows.
_S_AT: Final = struct.Struct(">BB2s")  # 0x08, 0x09
_S_TX: Final = struct.Struct(">BBQHBB")  # 0x10
_S_EXA: Final = struct.Struct(">BBQHBBHHBB")  # 0x11
_S_RAT: Final = struct.Struct(">BBQHB2s")  # 0x17
_S_ATR: Final = struct.Struct(">BB2sB")  # 0x88
_S_MS: Final = struct.Struct(">BB")  # 0x8A
_S_TXS: Final = struct.Struct(">BBHBBB")  # 0x8B
_S_RX: Final = struct.Struct(">BQHB")  # 0x90
_S_ERX: Final = struct.Struct(">BQHBBHHB")  # 0x91
_S_NI_HEAD: Final = struct.Struct(">BQHBHQ")  # 0x95 up to the NI string
_S_NI_TAIL: Final = struct.Struct(">HBBHH")  # 0x95 after the NI string's 0x00
_S_RATR: Final = struct.Struct(">BBQH2sB")  # 0x97


@dataclass(frozen=True, slots=True)
class AtCommand:
    """0x08 AT Command: query or set a parameter of the local XBee."""

    frame_type: ClassVar[int] = 0x08
    frame_id: int
    command: bytes
    parameter: bytes = b""

    def __post_init__(self) -> None:
        _check_uint(self, "frame_id", self.frame_id, 8)
        _check_bytes(self, "command", self.command, 2)
        _check_bytes(self, "parameter", self.parameter)

    def frame_data(self) -> bytes:
        return _S_AT.pack(self.frame_type, self.frame_id, self.command) + self.parameter


@dataclass(frozen=True, slots=True)
class AtCommandQueue:
    """0x09 AT Command Queue Parameter Value: like 0x08, applied on AC or a later 0x08."""

    frame_type: ClassVar[int] = 0x09
    frame_id: int
    command: bytes
    parameter: bytes = b""

    def __post_init__(self) -> None:
        _check_uint(self, "frame_id", self.frame_id, 8)
        _check_bytes(self, "command", self.command, 2)
        _check_bytes(self, "parameter", self.parameter)

    def frame_data(self) -> bytes:
        return _S_AT.pack(self.frame_type, self.frame_id, self.command) + self.parameter


@dataclass(frozen=True, slots=True)
class TransmitRequest:
    """0x10 Transmit Request: RF data to dest64/dest16 (BROADCAST64, COORDINATOR64, UNKNOWN16)."""

    frame_type: ClassVar[int] = 0x10
    frame_id: int
    dest64: int
    dest16: int
    radius: int
    options: int
    data: bytes

    def __post_init__(self) -> None:
        _check_uint(self, "frame_id", self.frame_id, 8)
        _check_uint(self, "dest64", self.dest64, 64)
        _check_uint(self, "dest16", self.dest16, 16)
        _check_uint(self, "radius", self.radius, 8)
        _check_uint(self, "options", self.options, 8)
        _check_bytes(self, "data", self.data)

    def frame_data(self) -> bytes:
        head = _S_TX.pack(
            self.frame_type, self.frame_id, self.dest64, self.dest16, self.radius, self.options
        )
        return head + self.data


@dataclass(frozen=True, slots=True)
class ExplicitAddressingCommand:
    """0x11 Explicit Addressing Command: a 0x10 that also names endpoints, cluster and profile.

    Layout (Zigbee user guide; digi-xbee's ExplicitAddressingPacket): frame id, dest64, dest16,
    source endpoint, destination endpoint, cluster id (2), profile id (2), broadcast radius,
    transmit options (TransmitOptions bits), RF data. Profile 0 with endpoints 0 is the Zigbee
    Device Object (ZDO): digi-xbee sends its requests this way when it opens a port.
    """

    frame_type: ClassVar[int] = 0x11
    frame_id: int
    dest64: int
    dest16: int
    src_endpoint: int
    dest_endpoint: int
    cluster_id: int
    profile_id: int
    broadcast_radius: int
    options: int
    data: bytes

    def __post_init__(self) -> None:
        _check_uint(self, "frame_id", self.frame_id, 8)
        _check_uint(self, "dest64", self.dest64, 64)
        _check_uint(self, "dest16", self.dest16, 16)
        _check_uint(self, "src_endpoint", self.src_endpoint, 8)
        _check_uint(self, "dest_endpoint", self.dest_endpoint, 8)
        _check_uint(self, "cluster_id", self.cluster_id, 16)
        _check_uint(self, "profile_id", self.profile_id, 16)
        _check_uint(self, "broadcast_radius", self.broadcast_radius, 8)
        _check_uint(self, "options", self.options, 8)
        _check_bytes(self, "data", self.data)

    def frame_data(self) -> bytes:
        head = _S_EXA.pack(
            self.frame_type,
            self.frame_id,
            self.dest64,
            self.dest16,
            self.src_endpoint,
            self.dest_endpoint,
            self.cluster_id,
            self.profile_id,
            self.broadcast_radius,
            self.options,
        )
        return head + self.data


@dataclass(frozen=True, slots=True)
class RemoteAtCommand:
    """0x17 Remote AT Command Request."""

    frame_type: ClassVar[int] = 0x17
    frame_id: int
    dest64: int
    dest16: int
    options: int
    command: bytes
    parameter: bytes = b""

    def __post_init__(self) -> None:
        _check_uint(self, "frame_id", self.frame_id, 8)
        _check_uint(self, "dest64", self.dest64, 64)
        _check_uint(self, "dest16", self.dest16, 16)
        _check_uint(self, "options", self.options, 8)
        _check_bytes(self, "command", self.command, 2)
        _check_bytes(self, "parameter", self.parameter)

    def frame_data(self) -> bytes:
        head = _S_RAT.pack(
            self.frame_type, self.frame_id, self.dest64, self.dest16, self.options, self.command
        )
        return head + self.parameter


@dataclass(frozen=True, slots=True)
class AtCommandResponse:
    """0x88 AT Command Response (status: AtStatus)."""

    frame_type: ClassVar[int] = 0x88
    frame_id: int
    command: bytes
    status: int
    data: bytes = b""

    def __post_init__(self) -> None:
        _check_uint(self, "frame_id", self.frame_id, 8)
        _check_bytes(self, "command", self.command, 2)
        _check_uint(self, "status", self.status, 8)
        _check_bytes(self, "data", self.data)

    def frame_data(self) -> bytes:
        return _S_ATR.pack(self.frame_type, self.frame_id, self.command, self.status) + self.data


@dataclass(frozen=True, slots=True)
class ModemStatus:
    """0x8A Modem Status (status: ModemStatusCode)."""

    frame_type: ClassVar[int] = 0x8A
    status: int

    def __post_init__(self) -> None:
        _check_uint(self, "status", self.status, 8)

    def frame_data(self) -> bytes:
        return _S_MS.pack(self.frame_type, self.status)


@dataclass(frozen=True, slots=True)
class TransmitStatus:
    """0x8B Transmit Status (delivery_status: DeliveryStatus, discovery: DiscoveryStatus)."""

    frame_type: ClassVar[int] = 0x8B
    frame_id: int
    dest16: int
    retries: int
    delivery_status: int
    discovery_status: int

    def __post_init__(self) -> None:
        _check_uint(self, "frame_id", self.frame_id, 8)
        _check_uint(self, "dest16", self.dest16, 16)
        _check_uint(self, "retries", self.retries, 8)
        _check_uint(self, "delivery_status", self.delivery_status, 8)
        _check_uint(self, "discovery_status", self.discovery_status, 8)

    def frame_data(self) -> bytes:
        return _S_TXS.pack(
            self.frame_type,
            self.frame_id,
            self.dest16,
            self.retries,
            self.delivery_status,
            self.discovery_status,
        )


@dataclass(frozen=True, slots=True)
class ReceivePacket:
    """0x90 Receive Packet (AO=0): RF data from src64/src16 (options: ReceiveOptions bits)."""

    frame_type: ClassVar[int] = 0x90
    src64: int
    src16: int
    options: int
    data: bytes

    def __post_init__(self) -> None:
        _check_uint(self, "src64", self.src64, 64)
        _check_uint(self, "src16", self.src16, 16)
        _check_uint(self, "options", self.options, 8)
        _check_bytes(self, "data", self.data)

    def frame_data(self) -> bytes:
        return _S_RX.pack(self.frame_type, self.src64, self.src16, self.options) + self.data


@dataclass(frozen=True, slots=True)
class ExplicitRxIndicator:
    """0x91 Explicit Rx Indicator (AO bit 0 set): 0x90 plus endpoints, cluster and profile."""

    frame_type: ClassVar[int] = 0x91
    src64: int
    src16: int
    src_endpoint: int
    dst_endpoint: int
    cluster_id: int
    profile_id: int
    options: int
    data: bytes

    def __post_init__(self) -> None:
        _check_uint(self, "src64", self.src64, 64)
        _check_uint(self, "src16", self.src16, 16)
        _check_uint(self, "src_endpoint", self.src_endpoint, 8)
        _check_uint(self, "dst_endpoint", self.dst_endpoint, 8)
        _check_uint(self, "cluster_id", self.cluster_id, 16)
        _check_uint(self, "profile_id", self.profile_id, 16)
        _check_uint(self, "options", self.options, 8)
        _check_bytes(self, "data", self.data)

    def frame_data(self) -> bytes:
        head = _S_ERX.pack(
            self.frame_type,
            self.src64,
            self.src16,
            self.src_endpoint,
            self.dst_endpoint,
            self.cluster_id,
            self.profile_id,
            self.options,
        )
        return head + self.data


@dataclass(frozen=True, slots=True)
class NodeIdentification:
    """0x95 Node Identification Indicator (a node joined or pressed commissioning).

    ``node_id`` is the NI string, stored as latin-1 so any byte round-trips (XBee NI is
    printable ASCII, at most 20 characters); on the wire it ends with 0x00.
    """

    frame_type: ClassVar[int] = 0x95
    src64: int
    src16: int
    options: int
    remote16: int
    remote64: int
    node_id: str
    parent16: int
    device_type: int
    source_event: int
    profile_id: int
    manufacturer_id: int

    def __post_init__(self) -> None:
        _check_uint(self, "src64", self.src64, 64)
        _check_uint(self, "src16", self.src16, 16)
        _check_uint(self, "options", self.options, 8)
        _check_uint(self, "remote16", self.remote16, 16)
        _check_uint(self, "remote64", self.remote64, 64)
        if not isinstance(self.node_id, str):
            raise ValueError(f"NodeIdentification.node_id must be a str, got {self.node_id!r}")
        if "\x00" in self.node_id or any(ord(c) > 0xFF for c in self.node_id):
            raise ValueError(
                f"NodeIdentification.node_id must be latin-1 text without NUL, got {self.node_id!r}"
            )
        _check_uint(self, "parent16", self.parent16, 16)
        _check_uint(self, "device_type", self.device_type, 8)
        _check_uint(self, "source_event", self.source_event, 8)
        _check_uint(self, "profile_id", self.profile_id, 16)
        _check_uint(self, "manufacturer_id", self.manufacturer_id, 16)

    def frame_data(self) -> bytes:
        head = _S_NI_HEAD.pack(
            self.frame_type, self.src64, self.src16, self.options, self.remote16, self.remote64
        )
        tail = _S_NI_TAIL.pack(
            self.parent16,
            self.device_type,
            self.source_event,
            self.profile_id,
            self.manufacturer_id,
        )
        return head + self.node_id.encode("latin-1") + b"\x00" + tail


@dataclass(frozen=True, slots=True)
class RemoteAtResponse:
    """0x97 Remote AT Command Response (status: AtStatus)."""

    frame_type: ClassVar[int] = 0x97
    frame_id: int
    src64: int
    src16: int
    command: bytes
    status: int
    data: bytes = b""

    def __post_init__(self) -> None:
        _check_uint(self, "frame_id", self.frame_id, 8)
        _check_uint(self, "src64", self.src64, 64)
        _check_uint(self, "src16", self.src16, 16)
        _check_bytes(self, "command", self.command, 2)
        _check_uint(self, "status", self.status, 8)
        _check_bytes(self, "data", self.data)

    def frame_data(self) -> bytes:
        head = _S_RATR.pack(
            self.frame_type, self.frame_id, self.src64, self.src16, self.command, self.status
        )
        return head + self.data


@dataclass(frozen=True, slots=True)
class UnknownFrame:
    """Any other frame type, or a known type whose data did not fit its fields; keeps its bytes."""

    frame_type: int
    payload: bytes = b""

    def __post_init__(self) -> None:
        _check_uint(self, "frame_type", self.frame_type, 8)
        _check_bytes(self, "payload", self.payload)

    def frame_data(self) -> bytes:
        return bytes((self.frame_type,)) + self.payload


Frame: TypeAlias = (
    AtCommand
    | AtCommandQueue
    | TransmitRequest
    | ExplicitAddressingCommand
    | RemoteAtCommand
    | AtCommandResponse
    | ModemStatus
    | TransmitStatus
    | ReceivePacket
    | ExplicitRxIndicator
    | NodeIdentification
    | RemoteAtResponse
    | UnknownFrame
)


# --- checksum, escaping, encoding ---------------------------------------------------------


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


_frame_id = 0


def next_frame_id() -> int:
    """Process-wide frame id counter 1..255 (0 asks the radio for no response frame)."""
    global _frame_id
    _frame_id = _frame_id % 255 + 1
    return _frame_id


# --- parsing ------------------------------------------------------------------------------

_Fields: TypeAlias = tuple[tuple[int, str], ...]

# Per type: the class, the header layout (type byte and fixed fields), (offset, name) of the
# fixed fields (to name the field a short frame cuts into), and whether a variable-length tail
# (data, parameter) follows. 0x95 has its own parser (NI string, then more fixed fields).
_LAYOUTS: Final[dict[int, tuple[type[Frame], struct.Struct, _Fields, bool]]] = {
    0x08: (AtCommand, _S_AT, ((1, "frame_id"), (2, "command")), True),
    0x09: (AtCommandQueue, _S_AT, ((1, "frame_id"), (2, "command")), True),
    0x10: (
        TransmitRequest,
        _S_TX,
        ((1, "frame_id"), (2, "dest64"), (10, "dest16"), (12, "radius"), (13, "options")),
        True,
    ),
    0x11: (
        ExplicitAddressingCommand,
        _S_EXA,
        (
            (1, "frame_id"),
            (2, "dest64"),
            (10, "dest16"),
            (12, "src_endpoint"),
            (13, "dest_endpoint"),
            (14, "cluster_id"),
            (16, "profile_id"),
            (18, "broadcast_radius"),
            (19, "options"),
        ),
        True,
    ),
    0x17: (
        RemoteAtCommand,
        _S_RAT,
        ((1, "frame_id"), (2, "dest64"), (10, "dest16"), (12, "options"), (13, "command")),
        True,
    ),
    0x88: (AtCommandResponse, _S_ATR, ((1, "frame_id"), (2, "command"), (4, "status")), True),
    0x8A: (ModemStatus, _S_MS, ((1, "status"),), False),
    0x8B: (
        TransmitStatus,
        _S_TXS,
        (
            (1, "frame_id"),
            (2, "dest16"),
            (4, "retries"),
            (5, "delivery_status"),
            (6, "discovery_status"),
        ),
        False,
    ),
    0x90: (ReceivePacket, _S_RX, ((1, "src64"), (9, "src16"), (11, "options")), True),
    0x91: (
        ExplicitRxIndicator,
        _S_ERX,
        (
            (1, "src64"),
            (9, "src16"),
            (11, "src_endpoint"),
            (12, "dst_endpoint"),
            (13, "cluster_id"),
            (15, "profile_id"),
            (17, "options"),
        ),
        True,
    ),
    0x95: (
        NodeIdentification,
        _S_NI_HEAD,
        ((1, "src64"), (9, "src16"), (11, "options"), (12, "remote16"), (14, "remote64")),
        True,
    ),
    0x97: (
        RemoteAtResponse,
        _S_RATR,
        ((1, "frame_id"), (2, "src64"), (10, "src16"), (12, "command"), (14, "status")),
        True,
    ),
}
_NI_TAIL_FIELDS: Final = (
    (0, "parent16"),
    (2, "device_type"),
    (3, "source_event"),
    (4, "profile_id"),
    (6, "manufacturer_id"),
)


def _too_short(code: int, fields: _Fields, base: int, need: int, got: int) -> FrameError:
    """Error naming the field that ``got`` bytes of frame data cut into (fields from ``base``)."""
    offset, name = fields[0]
    for field_offset, field in fields:
        if base + field_offset <= got:
            offset, name = field_offset, field
    return FrameError(
        f"{_LAYOUTS[code][0].__name__} (0x{code:02X}) too short: field {name} at offset "
        f"{base + offset} needs {need} bytes of frame data, got {got}"
    )


def _too_long(code: int, size: int, got: int) -> FrameError:
    return FrameError(
        f"{_LAYOUTS[code][0].__name__} (0x{code:02X}) too long: unexpected bytes at offset "
        f"{size}, frame data must be {size} bytes, got {got}"
    )


def _make_parser(code: int, framed: bool = False) -> Callable[[bytes], Frame]:
    """Parser of one frame type's data, generated so the hot path is a few C calls.

    struct gives ints in range and bytes slices, so the field checks of ``__post_init__`` (and
    the ``object.__setattr__`` calls of a frozen dataclass's ``__init__``) would cost more than
    everything else in decoding a frame: the fields are set through the slots' descriptors
    instead, unrolled as dataclasses does with its generated ``__init__``. The result equals
    (==, hash) the checked constructor's. ``framed``: the input is LEN + frame data + checksum
    (the decoder's unescaped segment), which saves slicing the frame data out first.
    """
    cls, header, names, tail = _LAYOUTS[code]
    size = header.size
    lo, trail = (2, 1) if framed else (0, 0)
    names_in_order = [f.name for f in fields(cls)]
    count = len(names_in_order) - (1 if tail else 0)
    values = [f"v{i}" for i in range(count)]
    namespace: dict[str, object] = {
        "new": object.__new__,
        "cls": cls,
        "unpack_from": header.unpack_from,
        "too_short": _too_short,
        "too_long": _too_long,
        "names": names,
    }
    lines = [
        "def parse(data):",
        f"    got = len(data) - {lo + trail}",
        f"    if got < {size}:",
        f"        raise too_short({code}, names, 0, {size}, got)",
    ]
    if not tail:
        lines += [f"    if got != {size}:", f"        raise too_long({code}, {size}, got)"]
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


def _parse_node_identification(data: bytes) -> Frame:
    head = _S_NI_HEAD.size
    if len(data) < head:
        raise _too_short(0x95, _LAYOUTS[0x95][2], 0, head + 1 + _S_NI_TAIL.size, len(data))
    end = data.find(0, head)
    if end < 0:
        raise FrameError(
            f"NodeIdentification (0x95) too short: field node_id at offset {head} has no "
            f"terminating 0x00 in {len(data)} bytes of frame data"
        )
    size = end + 1 + _S_NI_TAIL.size
    if len(data) < size:
        raise _too_short(0x95, _NI_TAIL_FIELDS, end + 1, size, len(data))
    if len(data) > size:
        raise _too_long(0x95, size, len(data))
    _, s64, s16, opts, r16, r64 = _S_NI_HEAD.unpack_from(data)
    parent, dtype, event, profile, manuf = _S_NI_TAIL.unpack_from(data, end + 1)
    ni = data[head:end].decode("latin-1")
    return NodeIdentification(s64, s16, opts, r16, r64, ni, parent, dtype, event, profile, manuf)


_PARSERS: Final[dict[int, Callable[[bytes], Frame]]] = {
    code: _make_parser(code) for code in _LAYOUTS if code != 0x95
}
_PARSERS[0x95] = _parse_node_identification
# The same for LEN + frame data + checksum, as the AP=2 decoder holds a frame.
_FRAMED_PARSERS: Final[dict[int, Callable[[bytes], Frame]]] = {
    code: _make_parser(code, framed=True) for code in _LAYOUTS if code != 0x95
}
_FRAMED_PARSERS[0x95] = lambda framed: _parse_node_identification(framed[2:-1])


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


# --- streaming decoder --------------------------------------------------------------------


@dataclass(slots=True)
class DecoderStats:
    """Counters of a FrameDecoder; ``bytes == frame_bytes + discarded_bytes + buffered``."""

    frames: int = 0  # frames returned (parse errors included, as UnknownFrame)
    bytes: int = 0  # bytes fed
    frame_bytes: int = 0  # wire bytes (delimiter, length, escapes, checksum) of frames returned
    checksum_errors: int = 0
    discarded_bytes: int = 0  # garbage and the bytes of every dropped candidate
    oversize_frames: int = 0  # declared length > max_frame_length
    empty_frames: int = 0  # declared length 0
    truncated_frames: int = 0  # AP=2: cut short by the next 0x7E
    parse_errors: int = 0  # checksum fine, data did not fit the type; returned as UnknownFrame


class FrameDecoder:
    """Streaming decoder: ``feed(chunk) -> list[Frame]``; see the module docstring.

    ``max_frame_length`` bounds the declared length (frame-data bytes); longer declarations are
    treated as corruption. 256 covers every Zigbee frame with the 84-byte maximum RF payload.
    """

    __slots__ = (
        "_acc",
        "_buf",
        "_dirty",
        "_esc",
        "_in_frame",
        "_max",
        "_need",
        "_ps",
        "_ps_start",
        "_wire",
        "api_mode",
        "stats",
    )

    def __init__(self, api_mode: int = 2, max_frame_length: int = 256) -> None:
        if api_mode not in (1, 2):
            raise ValueError(f"api_mode must be 1 or 2, got {api_mode!r}")
        if not 1 <= max_frame_length <= 0xFFFF:
            raise ValueError(f"max_frame_length must be in 1..65535, got {max_frame_length!r}")
        self.api_mode = api_mode
        self._max = max_frame_length
        self.stats = DecoderStats()
        # AP=2: the segment after a 0x7E, unescaped so far (length, frame data, checksum).
        self._in_frame = False
        self._acc = bytearray()
        self._esc = False  # the segment's last wire byte so far was an escape 0x7D
        self._need = -1  # LEN + 3 once the length is known
        self._wire = 0  # wire bytes of the segment so far, delimiter included
        # AP=1: unconsumed bytes, starting at the next candidate 0x7E (or empty).
        self._buf = bytearray()
        # AP=1 prefix sums after a failed candidate: _ps[i] = sum(_buf[_ps_start:_ps_start+i]).
        self._ps: list[int] = []
        self._ps_start = 0
        self._dirty = False  # a candidate failed its checksum: check with prefix sums

    @property
    def buffered(self) -> int:
        """Wire bytes held for a frame not complete yet."""
        if self.api_mode == 2:
            return self._wire if self._in_frame else 0
        return len(self._buf)

    def feed(self, data: bytes) -> list[Frame]:
        """Frames completed by ``data`` (any chunk of the stream). Never raises."""
        if not data:
            return []
        self.stats.bytes += len(data)
        if self.api_mode == 2:
            return self._feed_escaped(bytes(data))
        return self._feed_plain(data)

    def _emit(self, out: list[Frame], body: bytes | bytearray, wire: int) -> None:
        """Parse checked frame data; a known type that does not fit becomes an UnknownFrame."""
        stats = self.stats
        stats.frames += 1
        stats.frame_bytes += wire
        data = bytes(body)
        parse = _PARSERS.get(data[0])
        if parse is None:
            out.append(UnknownFrame(data[0], data[1:]))
            return
        try:
            out.append(parse(data))
        except FrameError:  # wrong size for the type; field ranges cannot fail after unpack
            stats.parse_errors += 1
            out.append(UnknownFrame(data[0], data[1:]))

    # AP=2 ---------------------------------------------------------------------------------

    def _take(self, data: bytes, pos: int, end: int, want: int) -> int:
        """Unescape up to ``want`` bytes of data[pos:end] (no 0x7E in it) into the segment.

        Returns the new position; one step per escape sequence, slices in between.
        """
        acc = self._acc
        if self._esc and pos < end and want > 0:
            acc.append(data[pos] ^ _ESCAPE_XOR)
            self._esc = False
            pos += 1
            want -= 1
        while want > 0 and pos < end:
            stop = pos + want
            if stop > end:
                stop = end
            k = data.find(ESCAPE, pos, stop)
            if k < 0:
                acc += data[pos:stop]
                want -= stop - pos
                pos = stop
                break
            acc += data[pos:k]
            want -= k - pos
            if k + 1 >= end:  # the escaped byte is in the next chunk
                self._esc = True
                pos = end
                break
            acc.append(data[k + 1] ^ _ESCAPE_XOR)
            want -= 1
            pos = k + 2
        return pos

    def _feed_escaped(self, data: bytes) -> list[Frame]:
        out: list[Frame] = []
        stats = self.stats
        n = len(data)
        pos = self._segment(data, 0, out) if self._in_frame else 0
        start = data.find(START_DELIMITER, pos)
        if start < 0:
            stats.discarded_bytes += n - pos
        else:
            stats.discarded_bytes += start - pos
            self._segments(data, start, out)
        return out

    def _segments(self, data: bytes, start: int, out: list[Frame]) -> None:
        """Every segment from the 0x7E at ``data[start]`` to the end of the chunk.

        One ``split`` cuts the chunk into segments. The good path: a segment that holds
        exactly one whole frame, canonically escaped, is checked and parsed right here. Any
        other (incomplete at the end of the chunk, a non-canonical escape, a bad or impossible
        length, bytes after the checksum) goes to the careful path, ``_segment``.
        """
        limit = self._max
        parsers = _FRAMED_PARSERS
        stats = self.stats
        frames = frame_bytes = checksum_errors = discarded = parse_errors = 0
        at = start  # offset of the current segment's 0x7E
        for seg in data[start + 1 :].split(b"\x7e"):
            end = at + 1 + len(seg)  # the next 0x7E, or n
            if 0x7D in seg:
                # Unescape with four C-level replaces. Each removes one byte per escape it
                # undoes and none creates a 0x7D (``7D 5D`` goes last), so every 0x7D started
                # a canonical escape exactly when the length fell by the number of 0x7D (and
                # surely when no 0x7D is left).
                plain = (
                    seg.replace(b"\x7d\x33", b"\x13")
                    .replace(b"\x7d\x31", b"\x11")
                    .replace(b"\x7d\x5e", b"\x7e")
                    .replace(b"\x7d\x5d", b"\x7d")
                )
                canonical = 0x7D not in plain or len(plain) == len(seg) - seg.count(0x7D)
            else:
                plain = seg
                canonical = True
            length = len(plain) - 3
            if canonical and 0 < length <= limit and ((plain[0] << 8) | plain[1]) == length:
                total = adler32(plain) - 1 if length < _ADLER_MAX else sum(plain)
                if (total - (length >> 8) - (length & 0xFF)) & 0xFF == 0xFF:
                    frames += 1
                    frame_bytes += end - at
                    parse = parsers.get(plain[2])
                    if parse is None:
                        out.append(UnknownFrame(plain[2], plain[3:-1]))
                    else:
                        try:
                            out.append(parse(plain))
                        except FrameError:
                            parse_errors += 1
                            out.append(UnknownFrame(plain[2], plain[3:-1]))
                else:
                    checksum_errors += 1
                    discarded += end - at
            else:
                # Careful path; what it leaves of the segment (after a frame, or after a
                # dropped length) is garbage up to the next 0x7E. At the end of the chunk it
                # may keep the segment pending instead (then pos == n).
                pos = self._segment(data, at, out)
                discarded += end - pos
            at = end
        stats.frames += frames
        stats.frame_bytes += frame_bytes
        stats.checksum_errors += checksum_errors
        stats.discarded_bytes += discarded
        stats.parse_errors += parse_errors

    def _segment(self, data: bytes, pos: int, out: list[Frame]) -> int:
        """The careful path: one segment, incrementally, across chunks if need be.

        Starts a segment when ``data[pos]`` is a 0x7E (else continues the pending one). Returns
        where the segment (or this chunk) ended; a completed frame ends the segment and the
        bytes after it, up to the next 0x7E, are left to the caller to discard.
        """
        stats = self.stats
        n = len(data)
        if not self._in_frame:
            self._in_frame = True
            self._acc.clear()
            self._esc = False
            self._need = -1
            self._wire = 1
            pos += 1
        end = data.find(START_DELIMITER, pos)
        if end < 0:
            end = n
        if self._need < 0:
            new = self._take(data, pos, end, 2 - len(self._acc))
            self._wire += new - pos
            pos = new
            if len(self._acc) < 2:
                if end < n:  # a new delimiter before the length was complete
                    stats.truncated_frames += 1
                    self._drop_segment()
                return pos
            length = (self._acc[0] << 8) | self._acc[1]
            if length == 0 or length > self._max:
                if length == 0:
                    stats.empty_frames += 1
                else:
                    stats.oversize_frames += 1
                self._drop_segment()
                return pos
            self._need = length + 3
        new = self._take(data, pos, end, self._need - len(self._acc))
        self._wire += new - pos
        pos = new
        acc = self._acc
        if len(acc) == self._need:
            self._in_frame = False
            body = acc[2:-1]
            if (sum(body) + acc[-1]) & 0xFF == 0xFF:
                self._emit(out, body, self._wire)
            else:
                stats.checksum_errors += 1
                stats.discarded_bytes += self._wire
        elif end < n:
            stats.truncated_frames += 1
            self._drop_segment()
        return pos

    def _drop_segment(self) -> None:
        self.stats.discarded_bytes += self._wire
        self._in_frame = False

    # AP=1 ---------------------------------------------------------------------------------

    def _feed_plain(self, data: bytes) -> list[Frame]:
        out: list[Frame] = []
        stats = self.stats
        buf = self._buf
        if buf:
            buf += data
            view: bytes | bytearray = buf
        else:
            view = data  # nothing pending: scan the chunk itself, copy only a leftover tail
        n = len(view)
        pos = 0
        limit = self._max
        while True:
            start = view.find(START_DELIMITER, pos)
            if start < 0:
                stats.discarded_bytes += n - pos
                pos = n
                break
            stats.discarded_bytes += start - pos
            pos = start
            if n - start < 3:
                break
            length = (view[start + 1] << 8) | view[start + 2]
            if length == 0 or length > limit:
                if length == 0:
                    stats.empty_frames += 1
                else:
                    stats.oversize_frames += 1
                stats.discarded_bytes += 1  # rescan from the byte after the bad 0x7E
                pos = start + 1
                continue
            end = start + length + 4
            if end > n:
                break
            if self._dirty:
                ok = self._window_sum(view, start + 3, end) == 0xFF
            elif length < _ADLER_MAX:
                ok = (adler32(view[start + 3 : end]) - 1) & 0xFF == 0xFF
            else:
                ok = (sum(view[start + 3 : end]) & 0xFF) == 0xFF
            if ok:
                self._emit(out, view[start + 3 : end - 1], length + 4)
                pos = end
                if self._dirty and self._ps_start + len(self._ps) - 1 <= end:
                    # Past every byte the prefix sums cover: back to the good path.
                    self._dirty = False
                    self._ps = []
            else:
                stats.checksum_errors += 1
                stats.discarded_bytes += 1
                pos = start + 1
                self._dirty = True
        # Keep the unconsumed tail; move the prefix sums' origin with it.
        if view is buf:
            del buf[:pos]  # CPython deletes from the front of a bytearray in O(1)
        else:
            buf[:] = view[pos:]
        if self._ps:
            self._ps_start -= pos
            self._trim_prefix(0)
        return out

    def _window_sum(self, view: bytes | bytearray, lo: int, hi: int) -> int:
        """sum(view[lo:hi]) & 0xFF from prefix sums, extending them over new bytes first.

        Candidates only move forward, so ``lo`` never goes below the prefix sums' origin and
        each byte is accumulated once.
        """
        ps = self._ps
        if not ps or self._ps_start + len(ps) - 1 < lo:
            ps.clear()
            ps.append(0)
            self._ps_start = lo
        covered = self._ps_start + len(ps) - 1
        if covered < hi:
            it = accumulate(view[covered:hi], initial=ps[-1])
            next(it)
            ps.extend(it)
        base = self._ps_start
        total = (ps[hi - base] - ps[lo - base]) & 0xFF
        self._trim_prefix(lo)
        return total

    def _trim_prefix(self, lo: int) -> None:
        """Forget prefix sums before ``lo`` once they are most of the list: amortised O(1)."""
        ps = self._ps
        dead = lo - self._ps_start
        if dead >= len(ps):
            self._ps = []
        elif dead > 64 and dead > len(ps) // 2:
            del ps[:dead]
            self._ps_start = lo
