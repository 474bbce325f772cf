"""digi-xbee 1.5.0 as a reference oracle for every frame type, in AP=1 and AP=2.

For each type, a few hundred frames with seeded random field values are built by digi-xbee;
our decoder must give the same frame data and field values, our encoder digi-xbee's bytes,
and digi-xbee's own ``build_frame`` must parse our bytes back to the same packet. digi-xbee
has no Node Identification (0x95) packet class, so 0x95 is built from the user guide's layout
and checked against ``build_frame``'s generic packet (it keeps the frame data).
"""

from __future__ import annotations

import random
from collections.abc import Callable
from typing import Any

import pytest
from digi.xbee.models.address import XBee16BitAddress, XBee64BitAddress
from digi.xbee.models.mode import OperatingMode
from digi.xbee.models.status import ATCommandStatus, DiscoveryStatus, TransmitStatus
from digi.xbee.models.status import ModemStatus as DigiModemStatus
from digi.xbee.packets import common
from digi.xbee.packets.base import DictKeys, XBeeAPIPacket
from digi.xbee.packets.factory import build_frame

from protocol import xbee
from protocol.xbee import Frame, FrameDecoder, encode_frame

EXAMPLES = 300
AT_STATUSES = [s for s in ATCommandStatus if s.code != 0xFF]
TX_STATUSES = [s for s in TransmitStatus if s.code != 0xFF]
DISCOVERY_STATUSES = [s for s in DiscoveryStatus if s.code != 0xFF]
MODEM_STATUSES = [s for s in DigiModemStatus if s.code != 0xFF]


def addr64(value: int) -> XBee64BitAddress:
    return XBee64BitAddress(bytearray(value.to_bytes(8, "big")))


def addr16(value: int) -> XBee16BitAddress:
    return XBee16BitAddress(bytearray(value.to_bytes(2, "big")))


def at_command(rng: random.Random) -> str:
    return "".join(rng.choice("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789%") for _ in range(2))


def payload(rng: random.Random, most: int = 84) -> bytes:
    # Bias towards the bytes AP=2 must escape, so every example exercises escaping.
    specials = b"\x7e\x7d\x11\x13"
    return bytes(
        rng.choice(specials) if rng.random() < 0.1 else rng.getrandbits(8)
        for _ in range(rng.randint(0, most))
    )


def u64(rng: random.Random) -> int:
    return rng.choice([0, 0xFFFF, 0x0013A20000000000 | rng.getrandbits(32), rng.getrandbits(64)])


# Each maker returns (digi-xbee packet, our frame) built from the same random values.
Maker = Callable[[random.Random], tuple[Any, Frame]]


def make_at(rng: random.Random) -> tuple[Any, Frame]:
    fid, cmd, param = rng.getrandbits(8), at_command(rng), payload(rng, 20)
    return (
        common.ATCommPacket(fid, cmd, bytearray(param) or None),
        xbee.AtCommand(fid, cmd.encode(), param),
    )


def make_at_queue(rng: random.Random) -> tuple[Any, Frame]:
    fid, cmd, param = rng.getrandbits(8), at_command(rng), payload(rng, 20)
    return (
        common.ATCommQueuePacket(fid, cmd, bytearray(param) or None),
        xbee.AtCommandQueue(fid, cmd.encode(), param),
    )


def make_tx(rng: random.Random) -> tuple[Any, Frame]:
    fid, d64, d16 = rng.getrandbits(8), u64(rng), rng.getrandbits(16)
    radius, opts, data = rng.getrandbits(8), rng.getrandbits(8), payload(rng)
    return (
        common.TransmitPacket(fid, addr64(d64), addr16(d16), radius, opts, bytearray(data)),
        xbee.TransmitRequest(fid, d64, d16, radius, opts, data),
    )


def make_explicit_addressing(rng: random.Random) -> tuple[Any, Frame]:
    fid, d64, d16 = rng.getrandbits(8), u64(rng), rng.getrandbits(16)
    sep, dep, cluster, profile = (
        rng.getrandbits(8),
        rng.getrandbits(8),
        rng.getrandbits(16),
        rng.getrandbits(16),
    )
    radius, opts, data = rng.getrandbits(8), rng.getrandbits(8), payload(rng)
    return (
        common.ExplicitAddressingPacket(
            fid,
            addr64(d64),
            addr16(d16),
            sep,
            dep,
            cluster,
            profile,
            radius,
            opts,
            bytearray(data) or None,
        ),
        xbee.ExplicitAddressingCommand(
            fid, d64, d16, sep, dep, cluster, profile, radius, opts, data
        ),
    )


def make_remote_at(rng: random.Random) -> tuple[Any, Frame]:
    fid, d64, d16, opts = rng.getrandbits(8), u64(rng), rng.getrandbits(16), rng.getrandbits(8)
    cmd, param = at_command(rng), payload(rng, 20)
    return (
        common.RemoteATCommandPacket(
            fid, addr64(d64), addr16(d16), opts, cmd, bytearray(param) or None
        ),
        xbee.RemoteAtCommand(fid, d64, d16, opts, cmd.encode(), param),
    )


def make_at_response(rng: random.Random) -> tuple[Any, Frame]:
    fid, cmd, status, data = (
        rng.getrandbits(8),
        at_command(rng),
        rng.choice(AT_STATUSES),
        payload(rng, 20),
    )
    return (
        common.ATCommResponsePacket(fid, cmd, status, bytearray(data) or None),
        xbee.AtCommandResponse(fid, cmd.encode(), status.code, data),
    )


def make_modem_status(rng: random.Random) -> tuple[Any, Frame]:
    status = rng.choice(MODEM_STATUSES)
    return common.ModemStatusPacket(status), xbee.ModemStatus(status.code)


def make_tx_status(rng: random.Random) -> tuple[Any, Frame]:
    fid, d16, retries = rng.getrandbits(8), rng.getrandbits(16), rng.getrandbits(8)
    delivery, discovery = rng.choice(TX_STATUSES), rng.choice(DISCOVERY_STATUSES)
    return (
        common.TransmitStatusPacket(fid, addr16(d16), retries, delivery, discovery),
        xbee.TransmitStatus(fid, d16, retries, delivery.code, discovery.code),
    )


def make_rx(rng: random.Random) -> tuple[Any, Frame]:
    s64, s16, opts, data = u64(rng), rng.getrandbits(16), rng.getrandbits(8), payload(rng)
    return (
        common.ReceivePacket(addr64(s64), addr16(s16), opts, bytearray(data)),
        xbee.ReceivePacket(s64, s16, opts, data),
    )


def make_explicit_rx(rng: random.Random) -> tuple[Any, Frame]:
    s64, s16 = u64(rng), rng.getrandbits(16)
    sep, dep, cluster, profile = (
        rng.getrandbits(8),
        rng.getrandbits(8),
        rng.getrandbits(16),
        rng.getrandbits(16),
    )
    opts, data = rng.getrandbits(8), payload(rng)
    return (
        common.ExplicitRXIndicatorPacket(
            addr64(s64), addr16(s16), sep, dep, cluster, profile, opts, bytearray(data)
        ),
        xbee.ExplicitRxIndicator(s64, s16, sep, dep, cluster, profile, opts, data),
    )


def make_remote_at_response(rng: random.Random) -> tuple[Any, Frame]:
    fid, s64, s16 = rng.getrandbits(8), u64(rng), rng.getrandbits(16)
    cmd, status, data = at_command(rng), rng.choice(AT_STATUSES), payload(rng, 20)
    return (
        common.RemoteATCommandResponsePacket(
            fid, addr64(s64), addr16(s16), cmd, status, bytearray(data) or None
        ),
        xbee.RemoteAtResponse(fid, s64, s16, cmd.encode(), status.code, data),
    )


MAKERS: dict[str, Maker] = {
    "0x08": make_at,
    "0x09": make_at_queue,
    "0x10": make_tx,
    "0x11": make_explicit_addressing,
    "0x17": make_remote_at,
    "0x88": make_at_response,
    "0x8A": make_modem_status,
    "0x8B": make_tx_status,
    "0x90": make_rx,
    "0x91": make_explicit_rx,
    "0x97": make_remote_at_response,
}


@pytest.mark.parametrize("type_name", list(MAKERS))
def test_digi_xbee_frames_agree_with_ours_in_both_api_modes(type_name: str) -> None:
    rng = random.Random(f"oracle-{type_name}")
    for _ in range(EXAMPLES):
        packet, frame = MAKERS[type_name](rng)
        digi_ap1, digi_ap2 = bytes(packet.output()), bytes(packet.output(escaped=True))
        # Our encoder gives digi-xbee's bytes.
        assert encode_frame(frame, api_mode=1) == digi_ap1
        assert encode_frame(frame, api_mode=2) == digi_ap2
        # Our decoder reads digi-xbee's bytes to the same frame data and fields.
        assert FrameDecoder(api_mode=1).feed(digi_ap1) == [frame]
        assert FrameDecoder(api_mode=2).feed(digi_ap2) == [frame]
        assert frame.frame_data() == bytes(packet.get_frame_spec_data())
        # digi-xbee parses our bytes back to the same packet.
        ours_ap1 = encode_frame(frame, api_mode=1)
        ours_ap2 = encode_frame(frame, api_mode=2)
        parsed1 = build_frame(bytearray(ours_ap1), OperatingMode.API_MODE)
        parsed2 = build_frame(XBeeAPIPacket.unescape_data(ours_ap2), OperatingMode.API_MODE)
        assert type(parsed1) is type(packet)
        assert bytes(parsed1.output()) == ours_ap1
        assert bytes(parsed2.output(escaped=True)) == ours_ap2


def test_digi_xbee_fields_match_ours_for_receive_packets() -> None:
    rng = random.Random("oracle-fields")
    for _ in range(EXAMPLES):
        _, frame = make_rx(rng)
        parsed = build_frame(bytearray(encode_frame(frame, 1)), OperatingMode.API_MODE)
        assert isinstance(frame, xbee.ReceivePacket)
        assert int.from_bytes(parsed.x64bit_source_addr.address, "big") == frame.src64
        assert int.from_bytes(parsed.x16bit_source_addr.address, "big") == frame.src16
        assert parsed.receive_options == frame.options
        assert bytes(parsed.rf_data or b"") == frame.data


def test_digi_xbee_fields_match_ours_for_explicit_addressing_commands() -> None:
    # Fields as digi-xbee parsed them from our bytes, read from to_dict(): in 1.5.0 the
    # ExplicitAddressingPacket.source_endpoint property returns the destination endpoint.
    rng = random.Random("oracle-fields-0x11")
    for _ in range(EXAMPLES):
        _, frame = make_explicit_addressing(rng)
        assert isinstance(frame, xbee.ExplicitAddressingCommand)
        for mode in (1, 2):
            wire = encode_frame(frame, mode)
            raw = XBeeAPIPacket.unescape_data(wire) if mode == 2 else bytearray(wire)
            parsed = build_frame(raw, OperatingMode.API_MODE)
            assert isinstance(parsed, common.ExplicitAddressingPacket)
            assert parsed.frame_id == frame.frame_id
            api = parsed.to_dict()[DictKeys.FRAME_SPEC_DATA][DictKeys.API_DATA]
            assert int.from_bytes(api[DictKeys.X64BIT_ADDR], "big") == frame.dest64
            assert int.from_bytes(api[DictKeys.X16BIT_ADDR], "big") == frame.dest16
            assert api[DictKeys.SOURCE_ENDPOINT] == frame.src_endpoint
            assert api[DictKeys.DEST_ENDPOINT] == frame.dest_endpoint
            assert api[DictKeys.CLUSTER_ID] == frame.cluster_id
            assert api[DictKeys.PROFILE_ID] == frame.profile_id
            assert api[DictKeys.BROADCAST_RADIUS] == frame.broadcast_radius
            assert api[DictKeys.TRANSMIT_OPTIONS] == frame.options
            assert bytes(api[DictKeys.RF_DATA] or b"") == frame.data


def node_identification_from_guide(rng: random.Random) -> tuple[bytes, xbee.NodeIdentification]:
    """0x95 frame data assembled field by field from the Zigbee user guide's table."""
    s64, s16, opts, r16, r64 = (
        u64(rng),
        rng.getrandbits(16),
        rng.getrandbits(8),
        rng.getrandbits(16),
        u64(rng),
    )
    ni = "".join(
        rng.choice("ABCDEFGHIJKLMNOPQRSTUVWXYZ -_0123456789") for _ in range(rng.randint(0, 20))
    )
    parent, dtype, event = rng.getrandbits(16), rng.randint(0, 2), rng.randint(1, 3)
    profile, manufacturer = 0xC105, 0x101E
    data = (
        b"\x95"
        + s64.to_bytes(8, "big")
        + s16.to_bytes(2, "big")
        + bytes([opts])
        + r16.to_bytes(2, "big")
        + r64.to_bytes(8, "big")
        + ni.encode("ascii")
        + b"\x00"
        + parent.to_bytes(2, "big")
        + bytes([dtype, event])
        + profile.to_bytes(2, "big")
        + manufacturer.to_bytes(2, "big")
    )
    frame = xbee.NodeIdentification(
        s64, s16, opts, r16, r64, ni, parent, dtype, event, profile, manufacturer
    )
    return data, frame


def test_node_identification_matches_guide_layout_and_digi_generic_parse() -> None:
    rng = random.Random("oracle-0x95")
    for _ in range(EXAMPLES):
        data, frame = node_identification_from_guide(rng)
        assert frame.frame_data() == data
        wire1 = b"\x7e" + len(data).to_bytes(2, "big") + data + bytes([0xFF - (sum(data) & 0xFF)])
        assert encode_frame(frame, 1) == wire1
        assert FrameDecoder(1).feed(wire1) == [frame]
        wire2 = encode_frame(frame, 2)
        assert bytes(XBeeAPIPacket.unescape_data(wire2)) == wire1
        assert FrameDecoder(2).feed(wire2) == [frame]
        parsed = build_frame(XBeeAPIPacket.unescape_data(wire2), OperatingMode.API_MODE)
        assert bytes(parsed.get_frame_spec_data()) == data
        assert bytes(parsed.output(escaped=True)) == wire2


def test_decoder_reads_a_digi_built_stream_in_random_chunks() -> None:
    rng = random.Random("oracle-stream")
    frames: list[Frame] = []
    wires: dict[int, list[bytes]] = {1: [], 2: []}
    for _ in range(EXAMPLES):
        packet, frame = rng.choice(list(MAKERS.values()))(rng)
        frames.append(frame)
        wires[1].append(bytes(packet.output()))
        wires[2].append(bytes(packet.output(escaped=True)))
    for mode, parts in wires.items():
        stream = b"".join(parts)
        decoder = FrameDecoder(api_mode=mode)
        out: list[Frame] = []
        pos = 0
        while pos < len(stream):
            step = rng.randint(1, 300)
            out += decoder.feed(stream[pos : pos + step])
            pos += step
        assert out == frames
        assert decoder.stats.frame_bytes == decoder.stats.bytes == len(stream)
