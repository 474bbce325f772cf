"""The port side of `wmsn-gateway doctor`: list serial ports, find the XBee on one, survey it.

`list_serial_ports()` names every port pyserial sees with its /dev/serial/by-id link and USB
vendor and product. `survey(port, want)` finds the radio, reads its settings, discovers the
network and listens to it, and returns a `gateway.core.commissioning.Survey` for `diagnose`:

1. Finding the radio: at each rate of `PROBE_BAUDS` (the gateway's own first, then the factory
   9600, then the rest) it writes one 0x08 AT "AP" query; a 0x88 answer says the rate and,
   through its value, the API mode (an AP query and its answer have no byte to escape, so they
   read the same in AP=1 and AP=2). When no rate answers it tries transparent mode at each rate:
   GT (1 s) of silence, `+++`, GT again, and looks for "OK\\r". So a radio that answers nothing
   costs about 2.5 s per rate.
2. Settings: VR HV CE ID CH AP AO BD NJ SH SL MY AI NI NT, one query at a time.
3. Network: ND, waiting the radio's own discovery time NT, plus every radio that announced
   its joining (0x95) meanwhile; then a remote AT DB per node.
4. Listening: every RF payload heard from the first query on counts for its sender
   (NodeStatus, DetectionReport, other), until `listen_s` have passed since discovery began.

`write_settings` is `--fix`: AP, BD, then WR, in API or transparent mode; each answer is read in
the mode and at the rate the command was sent in. It writes nothing unless called. Timing
bounds here are waits for a radio's answer, never measurements.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import serial
from serial.tools import list_ports

from gateway.core.commissioning import CODE_OF_BAUD, NodeSurvey, Survey, Wanted
from protocol import layout as L
from protocol import messages as M
from protocol import xbee as X

__all__ = [
    "PROBE_BAUDS",
    "PortInfo",
    "RadioPort",
    "list_serial_ports",
    "survey",
    "write_settings",
]

PROBE_BAUDS: tuple[int, ...] = (9600, 19200, 38400, 57600, 115200, 230400)
SETTINGS: tuple[bytes, ...] = (
    b"VR",
    b"HV",
    b"CE",
    b"ID",
    b"CH",
    b"AP",
    b"AO",
    b"BD",
    b"NJ",
    b"SH",
    b"SL",
    b"MY",
    b"AI",
    b"NI",
    b"NT",
)
GUARD_S = 1.1  # a little over GT's default 1 s
ANSWER_S = 0.5  # how long a local AT answer may take
REMOTE_S = 2.0  # how long a remote AT answer may take (a radio hop and back)
PROBE_ID = 0x52  # frame ids with no byte to escape
_VENDORS = {0x0403: "FTDI", 0x10C4: "Silicon Labs"}
CAMERAS = {L.PIXY_NONE: "none", L.PIXY_CMUCAM5: "Pixy (CMUcam5)", L.PIXY_PIXY2: "Pixy2"}


@dataclass(frozen=True, slots=True)
class PortInfo:
    device: str
    by_id: str | None
    vendor: str | None  # FTDI, Silicon Labs, Digi, or the USB manufacturer string
    product: str | None
    vid: int | None
    pid: int | None
    serial_number: str | None

    def describe(self) -> str:
        parts = [self.device]
        if self.by_id:
            parts.append(f"({self.by_id})")
        usb = " ".join(p for p in (self.vendor, self.product) if p)
        if usb:
            parts.append(usb)
        if self.vid is not None and self.pid is not None:
            parts.append(f"[{self.vid:04x}:{self.pid:04x}]")
        if self.serial_number:
            parts.append(f"serial {self.serial_number}")
        return "  ".join(parts)


def list_serial_ports(by_id_dir: Path = Path("/dev/serial/by-id")) -> list[PortInfo]:
    """Every serial port pyserial lists, with its by-id link and USB identity when it has one."""
    links: dict[str, str] = {}
    if by_id_dir.is_dir():
        for link in sorted(by_id_dir.iterdir()):
            links[str(link.resolve())] = str(link)
    out = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        maker = p.manufacturer or None
        vendor = _VENDORS.get(p.vid) if p.vid is not None else None
        if maker and "digi" in maker.lower():
            vendor = "Digi"
        out.append(
            PortInfo(
                p.device,
                links.get(str(Path(p.device).resolve())),
                vendor or maker,
                p.product or (p.description if p.description not in (None, "n/a") else None),
                p.vid,
                p.pid,
                p.serial_number,
            )
        )
    return out


class RadioPort:
    """An open serial port that speaks XBee API frames (AP=1/2) or transparent-mode text."""

    def __init__(self, port: str, baud: int) -> None:
        self.port = port
        self.ser = serial.serial_for_url(port, baudrate=baud, timeout=0.05)
        self.api_mode = 2
        self.decoder = X.FrameDecoder(2)
        self._next_id = 0x20
        self.rf: list[tuple[int, bytes]] = []  # (src64, RF data) heard so far
        self.announced: list[X.NodeIdentification] = []  # 0x95: radios that joined meanwhile

    @property
    def baud(self) -> int:
        return int(self.ser.baudrate)

    def set_baud(self, baud: int) -> None:
        self.ser.baudrate = baud
        self.flush_input()

    def set_api_mode(self, mode: int) -> None:
        self.api_mode = mode
        self.decoder = X.FrameDecoder(mode)

    def flush_input(self) -> None:
        time.sleep(0.02)
        self.ser.reset_input_buffer()
        self.decoder = X.FrameDecoder(self.api_mode)

    def close(self) -> None:
        self.ser.close()

    def frame_id(self) -> int:
        fid = self._next_id
        self._next_id = 0x20 + (self._next_id - 0x1F) % 0x50  # 0x20..0x6F: none to escape
        return fid

    def send(self, frame: X.Frame) -> None:
        self.ser.write(X.encode_frame(frame, self.api_mode))

    def read_raw(self, seconds: float) -> bytes:
        end = time.monotonic() + seconds
        got = bytearray()
        while time.monotonic() < end:
            got += self.ser.read(max(1, self.ser.in_waiting))
        return bytes(got)

    def frames(self, seconds: float, stop: object = None) -> list[X.Frame]:
        """Frames read for up to `seconds` (until one for which `stop(frame)` is true); RF data
        frames are also kept in `rf`."""
        end = time.monotonic() + seconds
        out: list[X.Frame] = []
        while time.monotonic() < end:
            data = self.ser.read(max(1, self.ser.in_waiting))
            for f in self.decoder.feed(data):
                out.append(f)
                if isinstance(f, X.ReceivePacket | X.ExplicitRxIndicator):
                    self.rf.append((f.src64, f.data))
                elif isinstance(f, X.NodeIdentification):
                    self.announced.append(f)
                if callable(stop) and stop(f):
                    return out
        return out

    def at(self, command: bytes, parameter: bytes = b"") -> X.AtCommandResponse | None:
        fid = self.frame_id()
        self.send(X.AtCommand(fid, command, parameter))

        def mine(f: X.Frame) -> bool:
            return isinstance(f, X.AtCommandResponse) and f.frame_id == fid

        for f in self.frames(ANSWER_S, mine):
            if isinstance(f, X.AtCommandResponse) and f.frame_id == fid:
                return f
        return None

    def remote_at(self, dest64: int, command: bytes) -> X.RemoteAtResponse | None:
        fid = self.frame_id()
        self.send(X.RemoteAtCommand(fid, dest64, X.UNKNOWN16, 0, command))

        def mine(f: X.Frame) -> bool:
            return isinstance(f, X.RemoteAtResponse) and f.frame_id == fid

        for f in self.frames(REMOTE_S, mine):
            if isinstance(f, X.RemoteAtResponse) and f.frame_id == fid:
                return f
        return None

    # --- transparent mode -------------------------------------------------------------------
    def command_mode(self) -> bool:
        """`+++` framed by the guard time; True when the radio answered OK."""
        time.sleep(GUARD_S)
        self.ser.reset_input_buffer()
        self.ser.write(b"+++")
        self.ser.flush()
        return b"OK\r" in self.read_raw(GUARD_S + 0.5)

    def text_command(self, line: str) -> list[bytes]:
        """One `ATxx` line in command mode; the answers it may have had, each a CR-ended
        token that is OK, ERROR or hex digits. Text answers share the line with whatever RF
        data the radio passes on meanwhile, so a reader asks whether OK is among them, or
        takes the longest hex token for a value."""
        self.ser.reset_input_buffer()
        self.ser.write(line.encode("ascii") + b"\r")
        got = self.read_raw(ANSWER_S)
        tokens = []
        for token in got.split(b"\r")[:-1]:  # the part after the last CR is unfinished
            if token.endswith((b"OK", b"ERROR")):
                tokens.append(b"OK" if token.endswith(b"OK") else b"ERROR")
                continue
            k = len(token)
            while k > 0 and token[k - 1 : k] in _HEX:
                k -= 1
            if k < len(token):
                tokens.append(token[k:])
        return tokens

    def text_value(self, command: str) -> int | None:
        """A parameter read in command mode (None when no answer could be read)."""
        values = [t for t in self.text_command(f"AT{command}") if t not in (b"OK", b"ERROR")]
        return int(max(values, key=len), 16) if values else None


_HEX = {bytes([c]) for c in b"0123456789ABCDEF"}


@dataclass(slots=True)
class Found:
    baud: int | None
    api_mode: int | None
    garbage: bool
    settings: dict[str, int] = field(default_factory=dict)  # read in transparent mode


def find_radio(radio: RadioPort, bauds: tuple[int, ...]) -> Found:
    """Step 1 of the module docstring; leaves `radio` at the rate and mode found."""
    garbage = False
    for baud in bauds:
        radio.set_baud(baud)
        radio.set_api_mode(1)
        radio.ser.write(X.encode_frame(X.AtCommand(PROBE_ID, b"AP"), 1))
        deadline = time.monotonic() + ANSWER_S
        data = bytearray()
        while time.monotonic() < deadline:
            data += radio.ser.read(max(1, radio.ser.in_waiting))
            for mode in (1, 2):
                for f in X.FrameDecoder(mode).feed(bytes(data)):
                    if (
                        isinstance(f, X.AtCommandResponse)
                        and f.frame_id == PROBE_ID
                        and f.command == b"AP"
                        and f.data
                    ):
                        radio.set_api_mode(f.data[0] if f.data[0] in (1, 2) else mode)
                        return Found(baud, radio.api_mode, garbage)
        garbage = garbage or bool(data)
    for baud in bauds:
        radio.set_baud(baud)
        if radio.command_mode():
            found = Found(baud, 0, garbage, {"AP": 0})
            for cmd in ("VR", "BD"):
                value = radio.text_value(cmd)
                if value is not None:
                    found.settings[cmd] = value
            radio.text_command("ATCN")
            return found
    return Found(None, None, garbage)


def probe_order(want: Wanted) -> tuple[int, ...]:
    """The gateway's own rate first, the factory 9600 next, then the others."""
    first = [want.baud] + ([9600] if want.baud != 9600 else [])
    return tuple(first + [b for b in PROBE_BAUDS if b not in first])


def survey(
    port: str, want: Wanted, listen_s: float = 10.0, bauds: tuple[int, ...] | None = None
) -> Survey:
    """Steps 1-4 of the module docstring on `port`."""
    radio = RadioPort(port, want.baud)
    try:
        found = find_radio(radio, bauds or probe_order(want))
        s = Survey(port, found.baud, found.api_mode, found.garbage, dict(found.settings))
        if found.api_mode in (1, 2):
            _read_settings(radio, s)
            _discover(radio, s, listen_s)
        return s
    finally:
        radio.close()


def _read_settings(radio: RadioPort, s: Survey) -> None:
    for cmd in SETTINGS:
        answer = radio.at(cmd)
        if answer is None or answer.status != X.AtStatus.OK:
            continue
        name = cmd.decode("ascii")
        if cmd == b"NI":
            s.node_identifier = answer.data.decode("ascii", "replace").strip()
        else:
            s.settings[name] = int.from_bytes(answer.data, "big") if answer.data else 0


def _discover(radio: RadioPort, s: Survey, listen_s: float) -> None:
    start = time.monotonic()
    nt_s = s.settings.get("NT", 0x3C) / 10.0
    fid = radio.frame_id()
    radio.send(X.AtCommand(fid, b"ND"))
    nodes: dict[int, NodeSurvey] = {}
    for f in radio.frames(nt_s + 1.0):
        if isinstance(f, X.AtCommandResponse) and f.frame_id == fid and len(f.data) >= 11:
            a16 = int.from_bytes(f.data[0:2], "big")
            a64 = int.from_bytes(f.data[2:10], "big")
            name = f.data[10:].split(b"\x00", 1)[0].decode("ascii", "replace")
            nodes[a64] = NodeSurvey(name or f"{a64:016X}", a64, a16)
    _add_announced(radio, nodes)
    for n in nodes.values():
        answer = radio.remote_at(n.address64, b"DB")
        if answer is not None and answer.status == X.AtStatus.OK and answer.data:
            n.db = answer.data[-1]
    left = listen_s - (time.monotonic() - start)
    if left > 0:
        radio.frames(left)
    _add_announced(radio, nodes)  # (no DB for those: they joined in the last seconds)
    s.listened_s = time.monotonic() - start
    s.nodes = sorted(nodes.values(), key=lambda n: n.name)
    for src64, data in radio.rf:
        node = nodes.get(src64)
        if node is None:
            s.unknown_senders += 1
            continue
        try:
            msg = M.decode(data)
        except M.DecodeError:
            node.other += 1
            continue
        if isinstance(msg, M.NodeStatus):
            node.statuses += 1
            node.firmware = f"{msg.fw_major}.{msg.fw_minor}"
            node.camera = CAMERAS.get(msg.pixy_type, f"type {msg.pixy_type}")
        elif isinstance(msg, M.DetectionReport):
            node.reports += 1
        else:
            node.other += 1


def _add_announced(radio: RadioPort, nodes: dict[int, NodeSurvey]) -> None:
    """The radios that announced their joining (0x95) and ND did not list."""
    for ann in radio.announced:
        if ann.remote64 not in nodes:
            name = ann.node_id or f"{ann.remote64:016X}"
            nodes[ann.remote64] = NodeSurvey(name, ann.remote64, ann.remote16)


def write_settings(port: str, found_baud: int, found_mode: int, want: Wanted) -> list[str]:
    """`--fix`: AP and BD as the gateway wants them, then WR. Returns what it did, one line per
    command; raises RuntimeError naming the command the radio refused or did not answer."""
    radio = RadioPort(port, found_baud)
    done: list[str] = []
    code = CODE_OF_BAUD[want.baud]
    try:
        if found_mode == 0:
            if not radio.command_mode():
                raise RuntimeError("the radio did not enter command mode (+++)")
            for line in (f"ATAP{want.api_mode}", f"ATBD{code:X}", "ATWR", "ATCN"):
                if b"OK" not in radio.text_command(line):
                    raise RuntimeError(f"the radio did not accept {line}")
                done.append(line)
            return done
        radio.set_api_mode(found_mode)
        for cmd, param in ((b"AP", want.api_mode), (b"BD", code), (b"WR", None)):
            answer = radio.at(cmd, b"" if param is None else bytes([param]))
            text = f"AT{cmd.decode()}{'' if param is None else f'{param:X}'}"
            if answer is None or answer.status != X.AtStatus.OK:
                raise RuntimeError(f"the radio did not accept {text}")
            done.append(text)
            if cmd == b"AP":
                radio.set_api_mode(want.api_mode)
            elif cmd == b"BD":
                radio.set_baud(want.baud)
        return done
    finally:
        radio.close()


# --- what `run` says on the bench -----------------------------------------------------------
_MESSAGE_NAMES = {
    L.MSG_DETECTION_REPORT: "DetectionReport",
    L.MSG_SYNC_BEACON: "SyncBeacon",
    L.MSG_RANGING_REPORT: "RangingReport",
    L.MSG_VISION_REPORT: "VisionReport",
    L.MSG_NODE_STATUS: "NodeStatus",
}
SILENT_WARNING_S = 5.0  # how long `run` waits for the coordinator's answers before it warns
LEFT_S = 15.0  # a node not heard this long has left (it reports every second)


class RunMonitor:
    """The live service's bench log, and its watch on a silent coordinator.

    INFO, one line of text each: a node joins (its first message, or a reboot), leaves (not
    heard for LEFT_S) and comes back; its first message of each type (NodeStatus with firmware
    and camera); the coordinator's settings once it has answered; and, when the coordinator
    has not answered SILENT_WARNING_S after it was asked, a warning with
    `commissioning.not_answering`'s sentence, which health keeps showing
    (`coordinator.status`: "not answering") until it answers. DEBUG: every frame received, by
    type, and every frame sent (beacons, queries). The service calls `frame`, `event` and
    `tick`; nothing here touches the port.
    """

    def __init__(self, port: str, baud: int, api_mode: int) -> None:
        import logging

        self.log = logging.getLogger("wmsn.network")
        self.port, self.baud, self.api_mode = port, baud, api_mode
        self._names: dict[int, int] = {}  # src64 -> node id
        self._heard: dict[int, float] = {}  # src64 -> last rx time
        self._left: set[int] = set()
        self._firsts: set[tuple[int, int]] = set()  # (src64, message type) seen
        self._warned_round: float | None = None
        self._last_type: dict[int, int] = {}  # src64 -> type of its latest message

    def _who(self, src64: int) -> str:
        node = self._names.get(src64)
        return f"node {node} ({src64:016X})" if node is not None else f"radio {src64:016X}"

    def frame(self, rx_time: float, frame: X.Frame) -> None:
        """A frame read from the port."""
        import logging

        data = frame.data if isinstance(frame, X.ReceivePacket | X.ExplicitRxIndicator) else b""
        if self.log.isEnabledFor(logging.DEBUG):
            src64 = getattr(frame, "src64", None)
            command = getattr(frame, "command", None)
            detail = f" from {src64:016X}" if src64 is not None else ""
            if data:
                detail += f" ({len(data)} bytes, {_MESSAGE_NAMES.get(data[0], f'type {data[0]}')})"
            elif isinstance(command, bytes):
                detail += f" AT{command.decode('ascii', 'replace')}"
            self.log.debug("rx 0x%02X %s%s", frame.frame_type, type(frame).__name__, detail)
        if isinstance(frame, X.NodeIdentification):
            self.log.info(
                "radio %s (%016X) announced itself (0x95 node identification)",
                frame.node_id or "?",
                frame.remote64,
            )
        if not isinstance(frame, X.ReceivePacket | X.ExplicitRxIndicator) or not data:
            return
        self._heard[frame.src64] = rx_time
        self._last_type[frame.src64] = data[0]
        if frame.src64 in self._left:
            self._left.discard(frame.src64)
            self.log.info("%s is heard again", self._who(frame.src64))
        first = (frame.src64, data[0])
        if frame.src64 in self._names and first not in self._firsts:
            self._firsts.add(first)
            if data[0] != L.MSG_NODE_STATUS:  # logged with its contents by `event`
                name = _MESSAGE_NAMES.get(data[0], f"message type {data[0]}")
                self.log.info("%s: first %s", self._who(frame.src64), name)

    def event(self, ev: object) -> None:
        """An event of the pipeline."""
        from gateway.core.events import CoordinatorChecked, NodeJoined, SendFrame, StatusReceived

        if isinstance(ev, NodeJoined):
            first = ev.src64 not in self._names
            self._names[ev.src64] = ev.node_id
            self._heard[ev.src64] = ev.time
            kind = self._last_type.get(ev.src64)
            if kind is not None and kind != L.MSG_NODE_STATUS:
                self._firsts.add((ev.src64, kind))
            self.log.info(
                "node %d %s: %016X, 16-bit %04X, first message %s",
                ev.node_id,
                "rebooted" if ev.rebooted else ("joined" if first else "is back"),
                ev.src64,
                ev.src16,
                _MESSAGE_NAMES.get(kind, "?") if kind is not None else "?",
            )
        elif isinstance(ev, StatusReceived):
            s = ev.status
            src = next((a for a, n in self._names.items() if n == s.node_id), None)
            key = (src if src is not None else -s.node_id, L.MSG_NODE_STATUS)
            if key not in self._firsts:
                self._firsts.add(key)
                self.log.info(
                    "node %d: first NodeStatus: firmware %d.%d, camera %s, up %.1f s, "
                    "%d reports sent, %d transmit failures",
                    s.node_id,
                    s.fw_major,
                    s.fw_minor,
                    CAMERAS.get(s.pixy_type, f"type {s.pixy_type}"),
                    s.uptime_ms / 1000,
                    s.reports_sent,
                    s.tx_failures,
                )
        elif isinstance(ev, CoordinatorChecked):
            st = ev.state
            self.log.info(
                "coordinator %s answers: firmware %s, hardware %s, AP=%s, AO=%s, %s baud, "
                "PAN %s, channel 0x%02X",
                st.get("address64"),
                st.get("firmware"),
                st.get("hardware"),
                st.get("api_mode"),
                st.get("api_options"),
                st.get("baud"),
                st.get("pan_id"),
                st.get("channel") or 0,
            )
        elif isinstance(ev, SendFrame):
            f = ev.frame
            dest = getattr(f, "dest64", None)
            self.log.debug(
                "tx 0x%02X %s (%s)%s",
                f.frame_type,
                type(f).__name__,
                ev.reason,
                f" to {dest:016X}" if dest is not None else "",
            )

    def tick(self, now: float, info: object, bytes_in: int) -> None:
        """Every service tick: the silent-coordinator watch and the nodes that left."""
        from gateway.core.commissioning import not_answering
        from gateway.core.coordinator import CoordinatorInfo

        assert isinstance(info, CoordinatorInfo)
        asked = info.asked_at
        if info.values:
            info.silence = None
        elif asked is not None and now - asked >= SILENT_WARNING_S:
            sentence = not_answering(self.port, now - asked, bytes_in, self.baud, self.api_mode)
            info.silence = sentence
            if self._warned_round != asked:
                self._warned_round = asked
                self.log.warning("%s", sentence)
        for src64, t in self._heard.items():
            if src64 not in self._left and now - t >= LEFT_S and src64 in self._names:
                self._left.add(src64)
                self.log.info("%s not heard for %.0f s: it has left", self._who(src64), now - t)


def no_port_configured() -> str:
    """`run`'s sentence when neither --serial nor serial.port names a port."""
    ports = list_serial_ports()
    listing = "; ".join(p.describe() for p in ports) if ports else "none found"
    return (
        f"no serial port given: pass --serial PORT or set serial.port in the config (ports "
        f"present: {listing}; `wmsn-gateway doctor` tells which one is the coordinator, and "
        "--serial emulator runs the built-in emulator)"
    )
