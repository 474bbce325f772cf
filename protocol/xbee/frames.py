"""XBee API frame types, each declared once: its type code and its fields in wire order.

A frame type is one class decorated with ``@frame_type(code)``. Each field's annotation says
its Python type and its wire form (``U8``, ``U16``, ``U64``, ``Fixed(n)``, ``Tail``, ``CString``)
with a one-line meaning. From that one declaration come the frozen, slotted dataclass, the
checks of its constructor (the error names class, field and range), ``frame_data()`` (the
encoder), each field's offset, and the fast parsers of ``protocol.xbee.codec``.

Guarantees: every frame is immutable and hashable; ``frame_data()`` of a frame that
constructed is its exact wire form; fields sit in the order of the Digi user guides' tables.
Not here: checksums, escaping and streams (``codec``, ``decoder``).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from operator import attrgetter
from typing import Annotated, ClassVar, Final, TypeAlias, TypeVar, dataclass_transform
from typing import get_args as _get_args
from typing import get_type_hints as _get_type_hints

from protocol.layout import BROADCAST64, COORDINATOR64, UNKNOWN16

__all__ = [
    "BROADCAST64",
    "COORDINATOR64",
    "FRAME_TYPES",
    "UNKNOWN16",
    "AtCommand",
    "AtCommandQueue",
    "AtCommandResponse",
    "AtStatus",
    "DeliveryStatus",
    "DiscoveryStatus",
    "ExplicitAddressingCommand",
    "ExplicitRxIndicator",
    "Frame",
    "FrameError",
    "FrameLayout",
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
]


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


# --- wire forms of fields ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Uint:
    """An unsigned big-endian integer of ``bits`` bits (8, 16, 32 or 64)."""

    bits: int
    doc: str

    @property
    def code(self) -> str:
        return {8: "B", 16: "H", 32: "I", 64: "Q"}[self.bits]

    @property
    def size(self) -> int:
        return self.bits // 8


@dataclass(frozen=True, slots=True)
class Fixed:
    """Exactly ``size`` raw bytes (an AT command's two letters)."""

    size: int
    doc: str

    @property
    def code(self) -> str:
        return f"{self.size}s"


@dataclass(frozen=True, slots=True)
class Tail:
    """The variable-length rest of the frame data (RF data, an AT parameter)."""

    doc: str


@dataclass(frozen=True, slots=True)
class CString:
    """Text ending with 0x00 on the wire, kept as latin-1 so any byte round-trips."""

    doc: str


def U8(doc: str) -> Uint:
    return Uint(8, doc)


def U16(doc: str) -> Uint:
    return Uint(16, doc)


def U64(doc: str) -> Uint:
    return Uint(64, doc)


_Wire: TypeAlias = Uint | Fixed | Tail | CString


@dataclass(frozen=True, slots=True)
class FieldDecl:
    """One field of a frame type: name, wire form, and offset in the frame data.

    ``offset`` counts from the type byte (offset 0); for fields after a CString it counts
    from the byte after the string's 0x00 (``after_string`` is then True).
    """

    name: str
    wire: _Wire
    offset: int
    after_string: bool = False


@dataclass(frozen=True, slots=True)
class FrameLayout:
    """The derived form of one frame type's declaration: what codec and encoder work from.

    ``head`` are the fixed fields after the type byte, ``string`` an optional CString after
    them and ``after`` the fixed fields after its 0x00, ``tail`` an optional variable rest.
    """

    code: int
    name: str
    fields: tuple[FieldDecl, ...]
    head: struct.Struct  # type byte + head fields
    head_fields: tuple[FieldDecl, ...]
    string: FieldDecl | None
    after: struct.Struct
    after_fields: tuple[FieldDecl, ...]
    tail: FieldDecl | None

    def offsets(self) -> dict[str, int]:
        return {f.name: f.offset for f in self.fields}


# --- validation -------------------------------------------------------------------------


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


def _check_text(frame: object, name: str, value: str) -> None:
    if not isinstance(value, str):
        raise ValueError(f"{type(frame).__name__}.{name} must be a str, got {value!r}")
    if "\x00" in value or any(ord(c) > 0xFF for c in value):
        raise ValueError(
            f"{type(frame).__name__}.{name} must be latin-1 text without NUL, got {value!r}"
        )


def _checker(decl: FieldDecl) -> Callable[[object, object], None]:
    name, wire = decl.name, decl.wire
    if isinstance(wire, Uint):
        bits = wire.bits
        return lambda frame, value: _check_uint(frame, name, value, bits)  # type: ignore[arg-type]
    if isinstance(wire, Fixed):
        size = wire.size
        return lambda frame, value: _check_bytes(frame, name, value, size)  # type: ignore[arg-type]
    if isinstance(wire, Tail):
        return lambda frame, value: _check_bytes(frame, name, value)  # type: ignore[arg-type]
    return lambda frame, value: _check_text(frame, name, value)  # type: ignore[arg-type]


# --- declaration --------------------------------------------------------------------------


def _layout(cls: type, code: int) -> FrameLayout:
    """The FrameLayout of a class from its annotated fields (in declaration order)."""
    decls: list[FieldDecl] = []
    head: list[FieldDecl] = []
    after: list[FieldDecl] = []
    string: FieldDecl | None = None
    tail: FieldDecl | None = None
    pos, after_string = 1, False
    for name, hint in _get_type_hints(cls, include_extras=True).items():
        wires = [m for m in getattr(hint, "__metadata__", ()) if isinstance(m, _Wire)]
        if not wires:
            continue  # ClassVar and other plain attributes
        (wire,) = wires
        if tail is not None:
            raise TypeError(f"{cls.__name__}.{name}: no field may follow the Tail field")
        if isinstance(wire, Tail):
            tail = FieldDecl(name, wire, pos, after_string)
            decls.append(tail)
            continue
        if isinstance(wire, CString):
            if string is not None:
                raise TypeError(f"{cls.__name__}.{name}: at most one CString field")
            string = FieldDecl(name, wire, pos)
            decls.append(string)
            pos, after_string = 0, True
            continue
        decl = FieldDecl(name, wire, pos, after_string)
        decls.append(decl)
        (after if after_string else head).append(decl)
        pos += struct.calcsize(">" + wire.code)
    if string is not None and tail is not None:
        raise TypeError(f"{cls.__name__}: a CString and a Tail cannot share a frame")
    return FrameLayout(
        code=code,
        name=cls.__name__,
        fields=tuple(decls),
        head=struct.Struct(">B" + "".join(f.wire.code for f in head)),  # type: ignore[union-attr]
        head_fields=tuple(head),
        string=string,
        after=struct.Struct(">" + "".join(f.wire.code for f in after)),  # type: ignore[union-attr]
        after_fields=tuple(after),
        tail=tail,
    )


def _getter(names: tuple[str, ...]) -> Callable[[object], tuple[object, ...]]:
    """A function giving the named attributes of a frame as a tuple."""
    if len(names) == 1:
        one = attrgetter(names[0])
        return lambda frame: (one(frame),)
    if not names:
        return lambda frame: ()
    return attrgetter(*names)


def _pack_function(lay: FrameLayout) -> Callable[[object], bytes]:
    """frame_data() for one layout: one struct.pack for the fixed fields, then the rest."""
    code, pack = lay.code, lay.head.pack
    head = _getter(tuple(f.name for f in lay.head_fields))
    if lay.string is not None:
        text = attrgetter(lay.string.name)
        after_pack, after = lay.after.pack, _getter(tuple(f.name for f in lay.after_fields))
        return lambda frame: (
            pack(code, *head(frame))
            + text(frame).encode("latin-1")
            + b"\x00"
            + after_pack(*after(frame))
        )
    if lay.tail is None:
        return lambda frame: pack(code, *head(frame))
    rest = attrgetter(lay.tail.name)
    return lambda frame: pack(code, *head(frame)) + rest(frame)


class _FrameBase:
    """What every declared frame type has: its code, its layout and ``frame_data()``."""

    __slots__ = ()
    frame_type: ClassVar[int]
    layout: ClassVar[FrameLayout]
    _pack: ClassVar[Callable[[object], bytes]]

    def frame_data(self) -> bytes:
        """The unescaped frame data: type byte and fields, without length and checksum."""
        return type(self)._pack(self)


_C = TypeVar("_C")


@dataclass_transform(frozen_default=True)
def frame_type(code: int | None = None) -> Callable[[type[_C]], type[_C]]:
    """Declare a frame type: ``@frame_type(0x10) class TransmitRequest(_FrameBase): ...``.

    Makes the class a frozen, slotted dataclass whose constructor checks every field against
    its wire form. ``code=None`` declares fields shared by several frame types (a base class
    the real ones derive from, adding only their code and docstring).
    """

    def declare(cls: type[_C]) -> type[_C]:
        lay = _layout(cls, code if code is not None else -1)
        checks = tuple((f.name, _checker(f)) for f in lay.fields)

        def __post_init__(self: object) -> None:
            for name, check in checks:
                check(self, getattr(self, name))

        cls.__post_init__ = __post_init__  # type: ignore[attr-defined]
        out = dataclass(frozen=True, slots=True)(cls)
        if code is not None:
            out.frame_type = code  # type: ignore[attr-defined]
            out.layout = lay  # type: ignore[attr-defined]
            out._pack = staticmethod(_pack_function(lay))  # type: ignore[attr-defined]
        return out

    return declare


# --- the frame types (Digi XBee Zigbee user guide, "API frames") -------------------------

_FRAME_ID = U8("frame id; 0 asks the radio for no response frame")
_DEST64 = U64("64-bit destination (BROADCAST64, COORDINATOR64 or a node's)")
_DEST16 = U16("16-bit destination, UNKNOWN16 when not known")
_SRC64 = U64("64-bit source address")
_SRC16 = U16("16-bit source address")
_COMMAND = Fixed(2, "two ASCII letters of the AT command")
_STATUS = U8("command status (AtStatus)")
_RF_DATA = Tail("RF data, the application message")


@frame_type()
class _AtCommandFields(_FrameBase):
    """The fields 0x08 and 0x09 share."""

    frame_id: Annotated[int, _FRAME_ID]
    command: Annotated[bytes, _COMMAND]
    parameter: Annotated[bytes, Tail("the value to set; empty to query")] = b""


@frame_type(0x08)
class AtCommand(_AtCommandFields):
    """0x08 AT Command: query or set a parameter of the local XBee."""


@frame_type(0x09)
class AtCommandQueue(_AtCommandFields):
    """0x09 AT Command Queue Parameter Value: like 0x08, applied on AC or a later 0x08."""


@frame_type(0x10)
class TransmitRequest(_FrameBase):
    """0x10 Transmit Request: RF data to dest64/dest16 (BROADCAST64, COORDINATOR64, UNKNOWN16)."""

    frame_id: Annotated[int, _FRAME_ID]
    dest64: Annotated[int, _DEST64]
    dest16: Annotated[int, _DEST16]
    radius: Annotated[int, U8("broadcast radius in hops; 0 for the network maximum")]
    options: Annotated[int, U8("TransmitOptions bits")]
    data: Annotated[bytes, _RF_DATA]


@frame_type(0x11)
class ExplicitAddressingCommand(_FrameBase):
    """0x11 Explicit Addressing Command: a 0x10 that also names endpoints, cluster and profile.

    Layout (Zigbee user guide; digi-xbee's ExplicitAddressingPacket). Profile 0 with endpoints 0
    is the Zigbee Device Object (ZDO): digi-xbee sends its requests this way when it opens a port.
    """

    frame_id: Annotated[int, _FRAME_ID]
    dest64: Annotated[int, _DEST64]
    dest16: Annotated[int, _DEST16]
    src_endpoint: Annotated[int, U8("source endpoint")]
    dest_endpoint: Annotated[int, U8("destination endpoint")]
    cluster_id: Annotated[int, U16("cluster id")]
    profile_id: Annotated[int, U16("profile id")]
    broadcast_radius: Annotated[int, U8("broadcast radius in hops")]
    options: Annotated[int, U8("TransmitOptions bits")]
    data: Annotated[bytes, _RF_DATA]


@frame_type(0x17)
class RemoteAtCommand(_FrameBase):
    """0x17 Remote AT Command Request."""

    frame_id: Annotated[int, _FRAME_ID]
    dest64: Annotated[int, _DEST64]
    dest16: Annotated[int, _DEST16]
    options: Annotated[int, U8("remote command options; 0x02 applies the change")]
    command: Annotated[bytes, _COMMAND]
    parameter: Annotated[bytes, Tail("the value to set; empty to query")] = b""


@frame_type(0x88)
class AtCommandResponse(_FrameBase):
    """0x88 AT Command Response (status: AtStatus)."""

    frame_id: Annotated[int, _FRAME_ID]
    command: Annotated[bytes, _COMMAND]
    status: Annotated[int, _STATUS]
    data: Annotated[bytes, Tail("the queried value; empty after a set")] = b""


@frame_type(0x8A)
class ModemStatus(_FrameBase):
    """0x8A Modem Status (status: ModemStatusCode)."""

    status: Annotated[int, U8("ModemStatusCode")]


@frame_type(0x8B)
class TransmitStatus(_FrameBase):
    """0x8B Transmit Status (delivery_status: DeliveryStatus, discovery: DiscoveryStatus)."""

    frame_id: Annotated[int, _FRAME_ID]
    dest16: Annotated[int, U16("16-bit address the frame went to")]
    retries: Annotated[int, U8("transmit retry count")]
    delivery_status: Annotated[int, U8("DeliveryStatus")]
    discovery_status: Annotated[int, U8("DiscoveryStatus")]


@frame_type(0x90)
class ReceivePacket(_FrameBase):
    """0x90 Receive Packet (AO=0): RF data from src64/src16 (options: ReceiveOptions bits)."""

    src64: Annotated[int, _SRC64]
    src16: Annotated[int, _SRC16]
    options: Annotated[int, U8("ReceiveOptions bits")]
    data: Annotated[bytes, _RF_DATA]


@frame_type(0x91)
class ExplicitRxIndicator(_FrameBase):
    """0x91 Explicit Rx Indicator (AO bit 0 set): 0x90 plus endpoints, cluster and profile."""

    src64: Annotated[int, _SRC64]
    src16: Annotated[int, _SRC16]
    src_endpoint: Annotated[int, U8("source endpoint")]
    dst_endpoint: Annotated[int, U8("destination endpoint")]
    cluster_id: Annotated[int, U16("cluster id")]
    profile_id: Annotated[int, U16("profile id")]
    options: Annotated[int, U8("ReceiveOptions bits")]
    data: Annotated[bytes, _RF_DATA]


@frame_type(0x95)
class NodeIdentification(_FrameBase):
    """0x95 Node Identification Indicator (a node joined or pressed commissioning).

    ``node_id`` is the NI string, stored as latin-1 so any byte round-trips (XBee NI is
    printable ASCII, at most 20 characters); on the wire it ends with 0x00.
    """

    src64: Annotated[int, _SRC64]
    src16: Annotated[int, _SRC16]
    options: Annotated[int, U8("ReceiveOptions bits")]
    remote16: Annotated[int, U16("16-bit address of the identified node")]
    remote64: Annotated[int, U64("64-bit address of the identified node")]
    node_id: Annotated[str, CString("NI string")]
    parent16: Annotated[int, U16("parent's 16-bit address, 0xFFFE for none")]
    device_type: Annotated[int, U8("0 coordinator, 1 router, 2 end device")]
    source_event: Annotated[int, U8("1 button, 2 joined, 3 power cycle")]
    profile_id: Annotated[int, U16("Digi profile id")]
    manufacturer_id: Annotated[int, U16("Digi manufacturer id")]


@frame_type(0x97)
class RemoteAtResponse(_FrameBase):
    """0x97 Remote AT Command Response (status: AtStatus)."""

    frame_id: Annotated[int, _FRAME_ID]
    src64: Annotated[int, _SRC64]
    src16: Annotated[int, _SRC16]
    command: Annotated[bytes, _COMMAND]
    status: Annotated[int, _STATUS]
    data: Annotated[bytes, Tail("the queried value; empty after a set")] = b""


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

# Every declared frame type, from the Frame union (the one list of them).
FRAME_TYPES: Final[tuple[type[_FrameBase], ...]] = tuple(
    t for t in _get_args(Frame) if t is not UnknownFrame
)
assert len({t.frame_type for t in FRAME_TYPES}) == len(FRAME_TYPES), "duplicate frame type code"
