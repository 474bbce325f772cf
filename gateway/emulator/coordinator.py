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

Misconfigured radios, for commissioning tests (`emulate --set xbee.NAME=VALUE`, `configure`):

    xbee.ap=0         transparent mode: no API frames; the nodes' RF data comes out raw; `+++`
                      framed by the guard time GT (1 s) of silence enters command mode ("OK\r"),
                      then `ATxx[value]\r` lines are answered in text until ATCN or CT (10 s)
    xbee.function=router   ZigBee Router API firmware (VR 23A7): it finds no network to join
                      (AI 0x21), so no node is heard and ND finds nothing
    xbee.silent=2,3   these nodes' radios join, answer ND and remote AT, but pass on nothing
                      from their Arduino (the XBee shield's serial switch on USB)

BD changes made with AT commands take effect after the answer has left at the old rate;
`baud_at(t)` says at which rate the UART was running at t (the pty garbles bytes when the
other side of the port runs at another rate, gateway/emulator/pty.py).
"""

from __future__ import annotations

import random
from collections.abc import Callable
from typing import Any, Generic, Protocol, TypeVar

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
    addresses, its NI string, whether it has joined, and its links' state."""

    @property
    def cfg(self) -> NodeAddress: ...
    @property
    def name(self) -> str: ...
    @property
    def joined(self) -> bool: ...
    @property
    def down_link(self) -> Link: ...
    @property
    def up_link(self) -> Link: ...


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


GUARD_TIME_US = 1_000_000  # GT default (0x3E8 ms)
COMMAND_TIMEOUT_US = 10_000_000  # CT default (0x64 x 100 ms)
FIRMWARE_VR = {"coordinator": 0x21A7, "router": 0x23A7}  # ZigBee Coordinator / Router API
AI_NO_PAN = 0x21  # association indication: the scan found no PAN to join
RADIO_PREFIX = "xbee."


def byte_time_us(nbytes: int, baud: int) -> int:
    return (nbytes * 10 * 1_000_000) // baud


def split_radio_settings(items: list[str]) -> tuple[dict[str, Any], list[str]]:
    """`--set` items: the `xbee.NAME=VALUE` ones as settings for `Coordinator.configure`, and
    the others (scenario parameters) unchanged. ValueError naming a bad one."""
    radio: dict[str, Any] = {}
    rest: list[str] = []
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not key.startswith(RADIO_PREFIX):
            rest.append(item)
            continue
        name, value = key[len(RADIO_PREFIX) :].lower(), value.strip()
        if not sep:
            raise ValueError(f"expected {key}=VALUE, got {item!r}")
        if name == "ap":
            if value not in ("0", "1", "2"):
                raise ValueError(f"{key}: expected 0, 1 or 2, got {value!r}")
            radio["ap"] = int(value)
        elif name == "function":
            if value not in FIRMWARE_VR:
                raise ValueError(f"{key}: expected coordinator or router, got {value!r}")
            radio["function"] = value
        elif name == "silent":
            try:
                radio["silent"] = frozenset(int(v) for v in value.split(",") if v.strip())
            except ValueError:
                raise ValueError(f"{key}: expected node ids like 2,3, got {value!r}") from None
        else:
            raise ValueError(
                f"unknown radio setting {key!r}; known: xbee.ap, xbee.function, xbee.silent"
            )
    return radio, rest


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
        self.function = "coordinator"
        self.silent: frozenset[int] = frozenset()  # node ids whose Arduino is not heard
        self.nj = 0xFF
        self._baud_changes: list[tuple[int, int]] = []  # (from when, baud) after the first
        self._initial_baud = baud
        # transparent mode (AP=0): `+++` detection and command mode
        self._last_in_us = -GUARD_TIME_US  # the end of the last byte received
        self._plus: list[int] = []  # end times of the `+` received so far
        self._command_mode = False
        self._line = bytearray()
        self._pending: dict[bytes, int] = {}  # AP and BD set in command mode, applied at CN/AC

    def configure(self, settings: dict[str, Any]) -> None:
        """Start as a misconfigured radio (module docstring); before the emulator runs."""
        if "ap" in settings:
            self._set_api_mode(int(settings["ap"]))
        self.function = str(settings.get("function", self.function))
        self.silent = frozenset(settings.get("silent", self.silent))

    def baud_at(self, t_us: int) -> int:
        """The UART's rate for a byte completing at `t_us`."""
        baud = self._initial_baud
        for since, b in self._baud_changes:
            if since < t_us:
                baud = b
        return baud

    def _set_api_mode(self, mode: int) -> None:
        self.api_mode = mode
        if mode and self.decoder.api_mode != mode:
            self.decoder = X.FrameDecoder(mode)
        self._command_mode = False
        self._plus.clear()

    def _set_baud(self, baud: int) -> None:
        if baud != self.baud:
            self.baud = baud
            self._baud_changes.append((self._uart_out_free, baud))

    # --- serial side ----------------------------------------------------------------------
    def emit(self, frame: X.Frame) -> None:
        if self.api_mode == 0:
            return  # a transparent-mode radio sends no API frames
        if self.function != "coordinator" and isinstance(frame, X.ModemStatus):
            return  # a router that found no network has nothing to report
        self._emit_wire(X.encode_frame(frame, self.api_mode))

    def _emit_wire(self, wire: bytes) -> None:
        start = max(self._now(), self._uart_out_free)
        done = start + byte_time_us(len(wire), self.baud)
        self._uart_out_free = done
        self.out.append((done, wire))

    def serial_in(self, data: bytes, at_us: int) -> None:
        start = max(at_us, self._uart_in_free)
        done = start + byte_time_us(len(data), self.baud)
        self._uart_in_free = done
        self._at(done, self._parse, bytes(data), start)

    def _parse(self, data: bytes, start_us: int) -> None:
        if self.api_mode == 0:
            self._transparent_in(data, start_us)
            return
        for frame in self.decoder.feed(data):
            self._handle(frame)

    # --- transparent mode (AP=0) ------------------------------------------------------------
    def _transparent_in(self, data: bytes, start_us: int) -> None:
        for i, b in enumerate(data):
            begin = start_us + byte_time_us(i, self.baud)
            end = start_us + byte_time_us(i + 1, self.baud)
            if self._command_mode:
                self._command_byte(b)
            elif b == ord("+") and (
                (not self._plus and begin - self._last_in_us >= GUARD_TIME_US)
                or (0 < len(self._plus) < 3 and begin - self._plus[-1] < GUARD_TIME_US)
            ):
                self._plus.append(end)
                if len(self._plus) == 3:
                    self._at(end + GUARD_TIME_US, self._guard_passed, end)
            else:
                self._plus.clear()  # data for the air; DH/DL of a coordinator point nowhere
            self._last_in_us = end
        if self._command_mode:
            self._at(self._last_in_us + COMMAND_TIMEOUT_US, self._command_timeout, self._last_in_us)

    def _guard_passed(self, third_plus_us: int) -> None:
        if self._last_in_us == third_plus_us and len(self._plus) == 3 and self.api_mode == 0:
            self._plus.clear()
            self._command_mode = True
            self._line.clear()
            self._emit_wire(b"OK\r")
            self._at(third_plus_us + COMMAND_TIMEOUT_US, self._command_timeout, third_plus_us)

    def _command_timeout(self, last_in_us: int) -> None:
        if self._command_mode and self._last_in_us == last_in_us:
            self._leave_command_mode()

    def _leave_command_mode(self) -> None:
        self._command_mode = False
        self._apply_pending()

    def _apply_pending(self) -> None:
        pending, self._pending = self._pending, {}
        if b"BD" in pending:
            self._set_baud(CODE_BAUDS.get(pending[b"BD"], pending[b"BD"]))
        if b"AP" in pending:
            self._set_api_mode(pending[b"AP"])

    def _command_byte(self, b: int) -> None:
        if b != 0x0D:
            self._line.append(b)
            return
        line, self._line = bytes(self._line).strip(), bytearray()
        answer = self._text_command(line)
        self._emit_wire(answer + b"\r")
        cmd = line[2:4].upper()
        if answer == b"OK" and cmd == b"CN":
            self._leave_command_mode()
        elif answer == b"OK" and cmd == b"AC":
            self._apply_pending()

    def _text_command(self, line: bytes) -> bytes:
        """One `ATxx[value]` line of command mode -> the radio's text answer."""
        if line.upper() == b"AT":
            return b"OK"
        if len(line) < 4 or line[:2].upper() != b"AT":
            return b"ERROR"
        cmd, text = line[2:4].upper(), line[4:].strip()
        if cmd in (b"CN", b"AC", b"WR"):
            return b"OK"
        if not text:
            if cmd == b"NI":
                return b"COORDINATOR"
            value = self._value(cmd)
            return b"ERROR" if value is None else b"%X" % int.from_bytes(value, "big")
        try:
            v = int(text, 16)
        except ValueError:
            return b"ERROR"
        if cmd in (b"AP", b"BD"):
            if (cmd == b"AP" and v not in (0, 1, 2)) or (cmd == b"BD" and v not in CODE_BAUDS):
                return b"ERROR"
            self._pending[cmd] = v
            return b"OK"
        status = self._apply(cmd, v.to_bytes(max(1, (v.bit_length() + 7) // 8), "big"))
        return b"OK" if status == X.AtStatus.OK else b"ERROR"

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
            b"MY": b"\x00\x00" if self.function == "coordinator" else b"\xff\xfe",
            b"NP": MAX_PAYLOAD.to_bytes(2, "big"),
            b"VR": FIRMWARE_VR[self.function].to_bytes(2, "big"),
            b"HV": b"\x1e\x46",  # XBee S2 (ZB)
            b"ID": self.pan_id.to_bytes(8, "big"),
            b"CH": bytes([self.channel]),
            b"NI": b"COORDINATOR",
            b"NT": bytes([self.nt]),
            b"NO": bytes([self.no]),
            # association indication: the network is up, or a router found none to join
            b"AI": b"\x00" if self.function == "coordinator" else bytes([AI_NO_PAN]),
            b"NJ": bytes([self.nj]),
            b"OP": self.pan_id.to_bytes(8, "big"),  # operating PAN ID
        }
        return values.get(bytes(cmd).upper())

    def _apply(self, cmd: bytes, param: bytes) -> int:
        """Set a parameter; returns the AT status."""
        c = bytes(cmd).upper()
        v = int.from_bytes(param, "big")
        if c == b"AP":
            if v not in (0, 1, 2):
                return X.AtStatus.INVALID_PARAMETER
            self._set_api_mode(v)
        elif c == b"AO":
            if v not in (0, 1, 3):
                return X.AtStatus.INVALID_PARAMETER
            self.ao = v
        elif c == b"BD":
            baud = CODE_BAUDS.get(v, v if v > 8 else 0)
            if baud <= 0:
                return X.AtStatus.INVALID_PARAMETER
            self._set_baud(baud)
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
        elif c == b"NJ":
            self.nj = v & 0xFF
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
            mode_before, baud_before, changes = self.api_mode, self.baud, len(self._baud_changes)
            status, data = int(self._apply(c, param)), b""
            # the answer still goes out in the mode and at the rate the command came in
            wire_mode, self.api_mode = self.api_mode, mode_before
            wire_baud, self.baud = self.baud, baud_before
            del self._baud_changes[changes:]
            answer = X.AtCommandResponse(frame_id, cmd, status, data) if frame_id else None
            self._later_in_mode(PROCESS_US, answer, wire_mode, wire_baud)
            return
        else:
            value = self._value(c)
            status, data = (
                (X.AtStatus.OK, value) if value is not None else (X.AtStatus.INVALID_COMMAND, b"")
            )
        if frame_id:
            self._later(PROCESS_US, X.AtCommandResponse(frame_id, cmd, status, data))

    def _later_in_mode(
        self, delay_us: int, frame: X.Frame | None, mode_after: int, baud_after: int
    ) -> None:
        def go() -> None:
            if frame is not None:
                self.emit(frame)
            self._set_api_mode(mode_after)
            self._set_baud(baud_after)

        self._at(self._now() + delay_us, go)

    def _node_discovery(self, frame_id: int) -> None:
        t = self._now()
        joined = [n for n in self.nodes.values() if n.joined and not n.down_link.is_offline(t)]
        if self.function != "coordinator":
            joined = []  # no network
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
        if n is None or not n.joined or self.function != "coordinator":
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
            b"VR": FIRMWARE_VR["router"].to_bytes(2, "big"),
            # -dBm of the last hop: a stand-in that grows with the link's loss rate
            b"DB": bytes([min(95, 40 + round(300 * n.up_link.loss))]),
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
        if self.function != "coordinator" or n.cfg.node_id in self.silent:
            return
        if self.api_mode == 0:
            self._emit_wire(rf)  # transparent mode: the payload as it came over the air
        elif self.ao & 1:
            self.emit(
                X.ExplicitRxIndicator(
                    n.cfg.address64, n.cfg.address16, 0xE8, 0xE8, 0x0011, PROFILE_DIGI, 0x01, rf
                )
            )
        else:
            self.emit(X.ReceivePacket(n.cfg.address64, n.cfg.address16, 0x01, rf))

    def joined(self, n: N) -> None:
        if self.function != "coordinator":
            return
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
