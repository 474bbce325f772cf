"""The published XBee API test vectors (../shared/REFERENCE.md) and hand-made edge cases."""

from __future__ import annotations

from typing import cast

import pytest

from protocol.xbee import (
    BROADCAST64,
    UNKNOWN16,
    AtCommand,
    AtCommandQueue,
    AtCommandResponse,
    DeliveryStatus,
    ExplicitAddressingCommand,
    ExplicitRxIndicator,
    Frame,
    FrameDecoder,
    FrameError,
    ModemStatus,
    ModemStatusCode,
    NodeIdentification,
    ReceivePacket,
    RemoteAtCommand,
    RemoteAtResponse,
    TransmitRequest,
    TransmitStatus,
    UnknownFrame,
    checksum,
    encode_frame,
    escape,
    parse_frame_data,
    unescape,
)


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


# (AP=1 bytes, AP=2 bytes or None when REFERENCE.md gives none, the frame they hold)
VECTORS: list[tuple[str, str | None, Frame]] = [
    (
        "7E 00 16 10 01 00 13 A2 00 40 0A 01 27 FF FE 00 00 54 78 44 61 74 61 30 41 13",
        "7E 00 16 10 01 00 7D 33 A2 00 40 0A 01 27 FF FE 00 00 54 78 44 61 74 61 30 41 7D 33",
        TransmitRequest(0x01, 0x0013A200400A0127, 0xFFFE, 0x00, 0x00, b"TxData0A"),
    ),
    (
        "7E 00 12 90 00 13 A2 00 87 65 43 21 56 14 01 54 78 44 61 74 61 B9",
        None,
        ReceivePacket(0x0013A20087654321, 0x5614, 0x01, b"TxData"),
    ),
    (
        "7E 00 18 91 00 13 A2 00 40 52 2B AA 7D 84 E0 E0 22 11 C1 05 02 52 78 44 61 74 61 52",
        None,
        ExplicitRxIndicator(
            0x0013A20040522BAA, 0x7D84, 0xE0, 0xE0, 0x2211, 0xC105, 0x02, b"RxData"
        ),
    ),
    (
        "7E 00 07 8B 01 7D 84 00 00 01 71",
        "7E 00 07 8B 01 7D 5D 84 00 00 01 71",
        TransmitStatus(0x01, 0x7D84, 0, DeliveryStatus.SUCCESS, 0x01),
    ),
    ("7E 00 05 88 01 4E 49 00 DF", None, AtCommandResponse(0x01, b"NI", 0x00, b"")),
    ("7E 00 07 88 01 54 50 00 FF FE D5", None, AtCommandResponse(0x01, b"TP", 0x00, b"\xff\xfe")),
    ("7E 00 02 8A 00 75", None, ModemStatus(ModemStatusCode.HARDWARE_RESET)),
    ("7E 00 02 8A 06 6F", None, ModemStatus(ModemStatusCode.COORDINATOR_STARTED)),
    ("7E 00 04 08 01 4D 59 50", None, AtCommand(0x01, b"MY")),
    (
        "7E 00 0F 17 01 00 13 A2 00 40 AD 14 2E FF FE 02 4E 49 6D",
        None,
        RemoteAtCommand(0x01, 0x0013A20040AD142E, 0xFFFE, 0x02, b"NI", b""),
    ),
    (
        "7E 00 13 97 55 00 13 A2 00 40 52 2B AA 7D 84 53 4C 00 40 52 2B AA F0",
        None,
        RemoteAtResponse(0x55, 0x0013A20040522BAA, 0x7D84, b"SL", 0x00, b"\x40\x52\x2b\xaa"),
    ),
]


@pytest.mark.parametrize(("ap1", "ap2", "frame"), VECTORS)
def test_reference_vector_decodes_to_exact_fields_and_reencodes(
    ap1: str, ap2: str | None, frame: Frame
) -> None:
    wire1 = hx(ap1)
    decoder = FrameDecoder(api_mode=1)
    assert decoder.feed(wire1) == [frame]
    assert encode_frame(frame, api_mode=1) == wire1
    assert frame.frame_data() == wire1[3:-1]
    assert checksum(frame.frame_data()) == wire1[-1]
    assert parse_frame_data(wire1[3:-1]) == frame
    assert decoder.stats.frames == 1
    assert decoder.stats.frame_bytes == decoder.stats.bytes == len(wire1)
    if ap2 is not None:
        wire2 = hx(ap2)
        assert encode_frame(frame, api_mode=2) == wire2
        assert FrameDecoder(api_mode=2).feed(wire2) == [frame]


@pytest.mark.parametrize(("ap1", "ap2", "frame"), VECTORS)
def test_reference_vector_byte_at_a_time_in_both_modes(
    ap1: str, ap2: str | None, frame: Frame
) -> None:
    for mode in (1, 2):
        wire = encode_frame(frame, api_mode=mode)
        decoder = FrameDecoder(api_mode=mode)
        out: list[Frame] = []
        for i in range(len(wire)):
            out += decoder.feed(wire[i : i + 1])
        assert out == [frame]
        assert decoder.stats.frame_bytes == len(wire)
        assert decoder.buffered == 0


def test_exact_field_values_of_the_receive_packet_vector() -> None:
    (frame,) = FrameDecoder(api_mode=1).feed(
        hx("7E 00 12 90 00 13 A2 00 87 65 43 21 56 14 01 54 78 44 61 74 61 B9")
    )
    assert isinstance(frame, ReceivePacket)
    assert frame.frame_type == 0x90
    assert frame.src64 == 0x0013A20087654321
    assert frame.src16 == 0x5614
    assert frame.options == 0x01
    assert frame.data == b"TxData"


def test_ap2_escapes_length_and_checksum_bytes() -> None:
    # 17 bytes of frame data: the length byte 0x11 is XON and must be escaped.
    frame = ReceivePacket(0x0013A20040000001, 0x1234, 0x01, b"\x00" * 5)
    wire = encode_frame(frame, api_mode=2)
    assert wire[:4] == hx("7E 00 7D 31")
    assert FrameDecoder(2).feed(wire) == [frame]
    # The checksum is escaped too: pick the status that makes it 0x7E (0xFF - 0x8A - s).
    status = (0xFF - 0x8A - 0x7E) & 0xFF
    wire = encode_frame(ModemStatus(status), api_mode=2)
    assert wire == bytes([0x7E, 0x00, 0x02, 0x8A, status, 0x7D, 0x5E])
    assert FrameDecoder(2).feed(wire) == [ModemStatus(status)]


def test_escape_and_unescape_each_special_byte() -> None:
    assert escape(hx("7E 7D 11 13 00")) == hx("7D 5E 7D 5D 7D 31 7D 33 00")
    assert unescape(hx("7D 5E 7D 5D 7D 31 7D 33 00")) == hx("7E 7D 11 13 00")
    assert unescape(encode_frame(AtCommand(0x13, b"NI"), 2)) == encode_frame(
        AtCommand(0x13, b"NI"), 1
    )
    with pytest.raises(ValueError, match="lone escape byte 0x7D at offset 2"):
        unescape(hx("00 01 7D"))


def test_node_identification_layout_from_the_user_guide() -> None:
    # src64, src16, options, remote16, remote64, NI "CAM1" + 00, parent16, device type
    # (1 = router), source event (1 = pushbutton), profile id C105, manufacturer id 101E.
    data = hx(
        "95 00 13 A2 00 40 52 2B AA 7D 84 02 7D 84 00 13 A2 00 40 52 2B AA"
        " 43 41 4D 31 00 FF FE 01 01 C1 05 10 1E"
    )
    frame = parse_frame_data(data)
    assert frame == NodeIdentification(
        src64=0x0013A20040522BAA,
        src16=0x7D84,
        options=0x02,
        remote16=0x7D84,
        remote64=0x0013A20040522BAA,
        node_id="CAM1",
        parent16=0xFFFE,
        device_type=1,
        source_event=1,
        profile_id=0xC105,
        manufacturer_id=0x101E,
    )
    assert frame.frame_data() == data
    for mode in (1, 2):
        assert FrameDecoder(mode).feed(encode_frame(frame, mode)) == [frame]


def test_zdo_node_descriptor_request_layout_from_the_user_guide() -> None:
    # What digi-xbee sends when it opens a port: a ZDO Node_Desc_req (profile 0, cluster
    # 0x0002, endpoints 0) to the coordinator itself (its SH/SL, 16-bit 0x0000); ZDO payload:
    # transaction sequence 0x09, NWK address of interest 0x0000 (little-endian).
    data = hx("11 09 00 13 A2 00 40 B0 C0 DE 00 00 00 00 00 02 00 00 00 00 09 00 00")
    frame = parse_frame_data(data)
    assert frame == ExplicitAddressingCommand(
        frame_id=0x09,
        dest64=0x0013A20040B0C0DE,
        dest16=0x0000,
        src_endpoint=0x00,
        dest_endpoint=0x00,
        cluster_id=0x0002,
        profile_id=0x0000,
        broadcast_radius=0x00,
        options=0x00,
        data=b"\x09\x00\x00",
    )
    assert frame.frame_data() == data
    # AP=2 escapes the type byte itself (0x11 is XON) and the 0x13 (XOFF) of the address.
    assert encode_frame(frame, 2) == hx(
        "7E 00 17 7D 31 09 00 7D 33 A2 00 40 B0 C0 DE 00 00 00 00 00 02 00 00 00 00 09 00 00 97"
    )
    assert checksum(data) == 0x97
    for mode in (1, 2):
        assert FrameDecoder(mode).feed(encode_frame(frame, mode)) == [frame]


def test_unknown_type_keeps_its_bytes() -> None:
    wire = encode_frame(UnknownFrame(0xA1, b"\x01\x02\x7e"), api_mode=1)
    (frame,) = FrameDecoder(1).feed(wire)
    assert frame == UnknownFrame(0xA1, b"\x01\x02\x7e")
    assert encode_frame(frame, 1) == wire


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (hx("90 00 13"), r"ReceivePacket \(0x90\) too short: field src64 at offset 1"),
        (
            hx("10 01 00 13 A2 00 40 0A 01 27 FF FE"),
            r"TransmitRequest \(0x10\) too short: field radius at offset 12 needs 14 bytes",
        ),
        (
            hx("11 01 00 13 A2 00 40 B0 C0 DE 00 00 00 00 00 02 00"),
            r"ExplicitAddressingCommand \(0x11\) too short: field profile_id at offset 16 "
            r"needs 20 bytes",
        ),
        (hx("8A"), r"ModemStatus \(0x8A\) too short: field status at offset 1"),
        (hx("8A 00 00"), r"ModemStatus \(0x8A\) too long: unexpected bytes at offset 2"),
        (hx("8B 01 7D 84 00"), r"TransmitStatus \(0x8B\) too short: field delivery_status"),
        (hx("08 01 4D"), r"AtCommand \(0x08\) too short: field command at offset 2"),
        (
            hx("95 00 13 A2 00 40 52 2B AA 7D 84 02 7D 84 00 13 A2 00 40 52 2B AA 43 41"),
            r"NodeIdentification \(0x95\) too short: field node_id at offset 22",
        ),
        (b"", r"empty frame data"),
    ],
)
def test_parse_errors_name_type_field_and_offset(data: bytes, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        parse_frame_data(data)


def test_too_short_known_type_is_counted_and_returned_as_unknown() -> None:
    wire = encode_frame(UnknownFrame(0x90, hx("00 13 A2")), api_mode=2)
    decoder = FrameDecoder(api_mode=2)
    assert decoder.feed(wire + encode_frame(ModemStatus(2), 2)) == [
        UnknownFrame(0x90, hx("00 13 A2")),
        ModemStatus(2),
    ]
    assert decoder.stats.parse_errors == 1
    assert decoder.stats.frames == 2


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: AtCommand(256, b"NI"), r"AtCommand.frame_id must be in 0..255, got 256"),
        (lambda: AtCommand(1, b"N"), r"AtCommand.command must be 2 bytes, got 1"),
        (
            lambda: TransmitRequest(1, 1 << 64, UNKNOWN16, 0, 0, b""),
            r"TransmitRequest.dest64 must be in 0..18446744073709551615",
        ),
        (
            lambda: TransmitRequest(1, BROADCAST64, 0x10000, 0, 0, b""),
            r"TransmitRequest.dest16 must be in 0..65535, got 65536",
        ),
        (lambda: ReceivePacket(0, 0, -1, b""), r"ReceivePacket.options must be in 0..255, got -1"),
        (lambda: ReceivePacket(0, 0, 0, "text"), r"ReceivePacket.data must be bytes"),  # type: ignore[arg-type]
        (
            lambda: ExplicitAddressingCommand(1, 0, 0, 0, 256, 0, 0, 0, 0, b""),
            r"ExplicitAddressingCommand.dest_endpoint must be in 0..255, got 256",
        ),
        (
            lambda: ExplicitAddressingCommand(1, 0, 0, 0, 0, 0x10000, 0, 0, 0, b""),
            r"ExplicitAddressingCommand.cluster_id must be in 0..65535, got 65536",
        ),
        (lambda: ModemStatus(1.0), r"ModemStatus.status must be an int"),  # type: ignore[arg-type]
        (
            lambda: NodeIdentification(0, 0, 0, 0, 0, "a\x00b", 0, 0, 0, 0, 0),
            r"node_id must be latin-1 text without NUL",
        ),
        (lambda: UnknownFrame(0x100, b""), r"UnknownFrame.frame_type must be in 0..255"),
    ],
)
def test_constructors_reject_out_of_range_fields(make: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make()  # type: ignore[operator]


def test_bytearray_fields_are_stored_as_bytes_and_frames_are_hashable() -> None:
    # The annotation says bytes; the constructor also takes a bytearray and stores bytes.
    frame = AtCommandQueue(7, cast(bytes, bytearray(b"ID")), cast(bytes, bytearray(b"\x12\x34")))
    assert type(frame.command) is bytes
    assert type(frame.parameter) is bytes
    assert hash(frame) == hash(AtCommandQueue(7, b"ID", b"\x12\x34"))


def test_encode_rejects_unknown_api_mode() -> None:
    with pytest.raises(ValueError, match="api_mode must be 1 or 2"):
        encode_frame(ModemStatus(0), api_mode=0)
