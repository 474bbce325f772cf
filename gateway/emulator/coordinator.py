"""The XBee coordinator as the gateway sees it on the serial port (AP=1 or AP=2).

Out of the serial port: 0x8A (coordinator started) at start; 0x90 Receive Packet for every
packet a node's radio delivers (0x91 Explicit Rx Indicator when AO=1), duplicates included;
0x8B Transmit Status for every 0x10 with a non-zero frame id, whose status is what happened on
the link (0x00 delivered and acknowledged, 0x21 network ACK failure after all retries, 0x24
address not found for a 64-bit address that never joined, 0x74 payload too large); 0x88 answers
to AT AP AO BD SH SL MY NP VR HV ID CH NI NT NO AI OP and ND (one answer per joined node, spread
over the discovery time NT); 0x95 Node Identification when a node joins.

0x11 Explicit Addressing frames: RF data to a node is sent like a 0x10 (the nodes do not look
at endpoints); a ZDO Node Descriptor request (profile 0, cluster 0x0002) addressed to the
coordinator itself is answered with 0x8B and a 0x91 Node_Desc_rsp (cluster 0x8002) describing a
coordinator, which is how digi-xbee learns the device's role when it opens the port; other ZDO
requests to itself get a 0x91 with status 0x84 (not supported).

Into the serial port: frames are decoded with `protocol.xbee.FrameDecoder` once their last byte
has crossed the UART at the configured baud. Bytes leave the UART in order, 10 bits per byte,
so a burst of frames queues behind the coordinator's UART like on the real device.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from typing import Generic, Protocol, TypeVar

from gateway.emulator.radio import Link
from protocol import layout as L
from protocol import xbee as X


class NodeAddress(Protocol):
    """A node's identity on the radio."""

    @property
    def node_id(self) -> int: ...
    @property
    def address16(self) -> int: ...
    @property
    def address64(self) -> int: ...


class RadioNode(Protocol):
    """What the coordinator needs of a node it serves (engine.NodeRuntime is one): its
    addresses, its NI string, whether it has joined, and its downlink's state."""

    @property
    def cfg(self) -> NodeAddress: ...
    @property
    def name(self) -> str: ...
    @property
    def joined(self) -> bool: ...
    @property
    def down_link(self) -> Link: ...


N = TypeVar("N", bound=RadioNode)

BAUD_CODES = L.BAUD_CODES
CODE_BAUDS = L.BAUD_RATES
PROCESS_US = 600  # the XBee's own turnaround between a frame in and its answer out
MAX_PAYLOAD = 84
PROFILE_DIGI = 0xC105
MANUFACTURER_DIGI = 0x101E
ND_TIMEOUT_DEFAULT = 0x3C  # NT, in 100 ms: 6 s
ZDO_NODE_DESC_REQ = 0x0002
ZDO_NOT_SUPPORTED = 0x84
# Zigbee node descriptor of a coordinator (13 bytes, little-endian fields): logical type 0,
# 2.4 GHz band, MAC capabilities 0x8F (alt. PAN coordinator, FFD, mains, rx on idle, allocate
# address), manufacturer 0x101E, max buffer 82, max in/out transfer 82, server mask 0.
COORDINATOR_NODE_DESCRIPTOR = bytes(
    [0x00, 0x40, 0x8F, 0x1E, 0x10, 0x52, 0x52, 0x00, 0x00, 0x00, 0x52, 0x00, 0x00]
)


def byte_time_us(nbytes: int, baud: int) -> int:
    return (nbytes * 10 * 1_000_000) // baud


class Coordinator(Generic[N]):
    def __init__(
        self,
        sim_at: Callable[..., None],
        now: Callable[[], int],
        api_mode: int,
        baud: int,
        address64: int,
        pan_id: int,
        channel: int,
        rng: random.Random,
        ao: int = 0,
    ) -> None:
        if api_mode not in (1, 2):
            raise ValueError(f"api_mode must be 1 or 2, got {api_mode}")
        self._at = sim_at
        self._now = now
        self.api_mode = api_mode
        self.ao = ao
        self.baud = baud
        self.address64 = address64
        self.pan_id = pan_id
        self.channel = channel
        self.rng = rng  # AT answers only, so queries never change what the nodes do
        self.nt = ND_TIMEOUT_DEFAULT
        self.no = 0
        self.decoder = X.FrameDecoder(api_mode)
        self.out: list[tuple[int, bytes]] = []
        self._uart_out_free = 0
        self._uart_in_free = 0
        self.nodes: dict[int, N] = {}  # by 64-bit address
        self._queued: list[tuple[bytes, bytes]] = []
        self.send_to_node: Callable[[N, bytes, int], None] | None = None

    # --- serial side ----------------------------------------------------------------------
    def emit(self, frame: X.Frame) -> None:
        wire = X.encode_frame(frame, self.api_mode)
        start = max(self._now(), self._uart_out_free)
        done = start + byte_time_us(len(wire), self.baud)
        self._uart_out_free = done
        self.out.append((done, wire))

    def serial_in(self, data: bytes, at_us: int) -> None:
        start = max(at_us, self._uart_in_free)
        done = start + byte_time_us(len(data), self.baud)
        self._uart_in_free = done
        self._at(done, self._parse, bytes(data))

    def _parse(self, data: bytes) -> None:
        for frame in self.decoder.feed(data):
            self._handle(frame)

    def _later(self, delay_us: int, frame: X.Frame) -> None:
        self._at(self._now() + delay_us, self.emit, frame)

    # --- frames from the gateway --------------------------------------------------------------
    def _handle(self, f: X.Frame) -> None:
        if isinstance(f, X.AtCommand):
            for cmd, param in self._queued:
                self._apply(cmd, param)
            self._queued.clear()
            self._at_command(f.frame_id, f.command, f.parameter)
        elif isinstance(f, X.AtCommandQueue):
            if f.parameter:
                self._queued.append((f.command, f.parameter))
                if f.frame_id:
                    self._later(PROCESS_US, X.AtCommandResponse(f.frame_id, f.command, 0))
            else:
                self._at_command(f.frame_id, f.command, b"")
        elif isinstance(f, X.TransmitRequest):
            self._transmit(f)
        elif isinstance(f, X.RemoteAtCommand):
            self._remote_at(f)
        elif isinstance(f, X.ExplicitAddressingCommand):
            self._explicit(f)

    def _value(self, cmd: bytes) -> bytes | None:
        values = {
            b"AP": bytes([self.api_mode]),
            b"AO": bytes([self.ao]),
            b"BD": BAUD_CODES.get(self.baud, self.baud).to_bytes(4, "big"),
            b"SH": (self.address64 >> 32).to_bytes(4, "big"),
            b"SL": (self.address64 & 0xFFFFFFFF).to_bytes(4, "big"),
            b"MY": b"\x00\x00",
            b"NP": MAX_PAYLOAD.to_bytes(2, "big"),
            b"VR": b"\x21\xa7",  # Zigbee coordinator, API firmware
            b"HV": b"\x1e\x46",  # XBee S2 (ZB)
            b"ID": self.pan_id.to_bytes(8, "big"),
            b"CH": bytes([self.channel]),
            b"NI": b"COORDINATOR",
            b"NT": bytes([self.nt]),
            b"NO": bytes([self.no]),
            b"AI": b"\x00",  # association indication: the network is up
            b"OP": self.pan_id.to_bytes(8, "big"),  # operating PAN ID
        }
        return values.get(bytes(cmd).upper())

    def _apply(self, cmd: bytes, param: bytes) -> int:
        """Set a parameter; returns the AT status."""
        c = bytes(cmd).upper()
        v = int.from_bytes(param, "big")
        if c == b"AP":
            if v not in (1, 2):
                return X.AtStatus.INVALID_PARAMETER
            self.api_mode = v
            self.decoder = X.FrameDecoder(v)
        elif c == b"AO":
            if v not in (0, 1, 3):
                return X.AtStatus.INVALID_PARAMETER
            self.ao = v
        elif c == b"BD":
            baud = CODE_BAUDS.get(v, v if v > 8 else 0)
            if baud <= 0:
                return X.AtStatus.INVALID_PARAMETER
            self.baud = baud
        elif c == b"ID":
            self.pan_id = v
        elif c == b"CH":
            if not 0x0B <= v <= 0x1A:
                return X.AtStatus.INVALID_PARAMETER
            self.channel = v
        elif c == b"NT":
            if not 0x20 <= v <= 0xFF:
                return X.AtStatus.INVALID_PARAMETER
            self.nt = v
        elif c == b"NO":
            if not 0 <= v <= 7:
                return X.AtStatus.INVALID_PARAMETER
            self.no = v
        elif c in (b"SH", b"SL", b"MY", b"NP", b"VR", b"HV", b"AI", b"OP"):
            return X.AtStatus.ERROR  # read-only
        elif c == b"NI":
            pass
        else:
            return X.AtStatus.INVALID_COMMAND
        return X.AtStatus.OK

    def _at_command(self, frame_id: int, cmd: bytes, param: bytes) -> None:
        c = bytes(cmd).upper()
        if c == b"ND":
            self._node_discovery(frame_id)
            return
        status: int
        if c in (b"AC", b"WR"):
            status, data = X.AtStatus.OK, b""
        elif param:
            mode_before = self.api_mode
            status, data = int(self._apply(c, param)), b""
            if frame_id:  # the answer still goes out in the mode the command came in
                wire_mode, self.api_mode = self.api_mode, mode_before
                self._later_in_mode(
                    PROCESS_US, X.AtCommandResponse(frame_id, cmd, status, data), wire_mode
                )
            return
        else:
            value = self._value(c)
            status, data = (
                (X.AtStatus.OK, value) if value is not None else (X.AtStatus.INVALID_COMMAND, b"")
            )
        if frame_id:
            self._later(PROCESS_US, X.AtCommandResponse(frame_id, cmd, status, data))

    def _later_in_mode(self, delay_us: int, frame: X.Frame, mode_after: int) -> None:
        def go() -> None:
            self.emit(frame)
            self.api_mode = mode_after

        self._at(self._now() + delay_us, go)

    def _node_discovery(self, frame_id: int) -> None:
        t = self._now()
        joined = [n for n in self.nodes.values() if n.joined and not n.down_link.is_offline(t)]
        delays = sorted(self.rng.randint(20_000, 900_000) for _ in joined)
        for n, d in zip(sorted(joined, key=lambda n: n.cfg.node_id), delays, strict=True):
            data = (
                n.cfg.address16.to_bytes(2, "big")
                + n.cfg.address64.to_bytes(8, "big")
                + n.name.encode("ascii")
                + b"\x00"
                + b"\xff\xfe"  # parent
                + b"\x01"  # router
                + b"\x00"  # status
                + PROFILE_DIGI.to_bytes(2, "big")
                + MANUFACTURER_DIGI.to_bytes(2, "big")
            )
            if frame_id:
                self._later(d, X.AtCommandResponse(frame_id, b"ND", X.AtStatus.OK, data))

    def _explicit(self, f: X.ExplicitAddressingCommand) -> None:
        """A 0x11 Explicit Addressing Command. One too short for its fixed fields never gets
        here: the decoder counts it as a parse error and gives an UnknownFrame, which is
        ignored, as the real module ignores it."""
        fid, dest64, dest16 = f.frame_id, f.dest64, f.dest16
        cluster, profile, data = f.cluster_id, f.profile_id, f.data
        # Itself: its own 64-bit address (digi-xbee's ZDO requests use SH/SL and MY 0x0000) or
        # COORDINATOR64 (the guide pairs it with 0xFFFE), whatever the 16-bit address.
        if dest64 not in (self.address64, X.COORDINATOR64):
            self._transmit(
                X.TransmitRequest(fid, dest64, dest16, f.broadcast_radius, f.options, data)
            )
            return
        if fid:
            self._later(PROCESS_US, X.TransmitStatus(fid, 0x0000, 0, X.DeliveryStatus.SUCCESS, 0))
        if profile != 0 or not data:
            return  # application data to itself: nothing listens on the coordinator
        seq = data[0]
        if cluster == ZDO_NODE_DESC_REQ:
            answer = bytes([seq, 0x00]) + (0).to_bytes(2, "little") + COORDINATOR_NODE_DESCRIPTOR
        else:
            answer = bytes([seq, ZDO_NOT_SUPPORTED])
        self._later(
            PROCESS_US + 2000,
            X.ExplicitRxIndicator(
                self.address64, 0x0000, 0x00, 0x00, cluster | 0x8000, 0x0000, 0x01, answer
            ),
        )

    def _remote_at(self, f: X.RemoteAtCommand) -> None:
        n = self.nodes.get(f.dest64)
        if not f.frame_id:
            return
        if n is None or not n.joined:
            self._later(
                50_000,
                X.RemoteAtResponse(
                    f.frame_id, f.dest64, f.dest16, f.command, X.AtStatus.TX_FAILURE
                ),
            )
            return
        c = bytes(f.command).upper()
        values = {
            b"SH": (n.cfg.address64 >> 32).to_bytes(4, "big"),
            b"SL": (n.cfg.address64 & 0xFFFFFFFF).to_bytes(4, "big"),
            b"MY": n.cfg.address16.to_bytes(2, "big"),
            b"NI": n.name.encode("ascii"),
            b"AP": b"\x02",
        }
        value = values.get(c)
        status = X.AtStatus.OK if value is not None else X.AtStatus.INVALID_COMMAND
        self._later(
            20_000,
            X.RemoteAtResponse(
                f.frame_id, n.cfg.address64, n.cfg.address16, f.command, status, value or b""
            ),
        )

    def _transmit(self, f: X.TransmitRequest) -> None:
        status: int
        if len(f.data) > MAX_PAYLOAD:
            if f.frame_id:
                self._later(
                    PROCESS_US,
                    X.TransmitStatus(
                        f.frame_id, X.UNKNOWN16, 0, X.DeliveryStatus.PAYLOAD_TOO_LARGE, 0
                    ),
                )
            return
        assert self.send_to_node is not None
        if f.dest64 == X.BROADCAST64:
            for n in self.nodes.values():
                if n.joined:
                    self.send_to_node(n, f.data, -1)
            if f.frame_id:
                self._later(PROCESS_US + 2000, X.TransmitStatus(f.frame_id, 0xFFFD, 0, 0, 0))
            return
        dest = self.nodes.get(f.dest64)
        if dest is None or not dest.joined:
            status = X.DeliveryStatus.ADDRESS_NOT_FOUND
            if f.frame_id:
                self._later(200_000, X.TransmitStatus(f.frame_id, X.UNKNOWN16, 0, status, 1))
            return
        self.send_to_node(dest, f.data, f.frame_id)

    # --- frames from the nodes ------------------------------------------------------------
    def received(self, n: N, rf: bytes) -> None:
        if self.ao & 1:
            self.emit(
                X.ExplicitRxIndicator(
                    n.cfg.address64, n.cfg.address16, 0xE8, 0xE8, 0x0011, PROFILE_DIGI, 0x01, rf
                )
            )
        else:
            self.emit(X.ReceivePacket(n.cfg.address64, n.cfg.address16, 0x01, rf))

    def joined(self, n: N) -> None:
        self.emit(
            X.NodeIdentification(
                n.cfg.address64,
                n.cfg.address16,
                0x02,
                n.cfg.address16,
                n.cfg.address64,
                n.name,
                0xFFFE,
                1,
                2,
                PROFILE_DIGI,
                MANUFACTURER_DIGI,
            )
        )
