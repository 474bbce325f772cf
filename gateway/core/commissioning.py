"""Commissioning rules: what is wrong with a coordinator and its network, one sentence each.

`diagnose(survey, want)` takes what `wmsn-gateway doctor` found on a port (a `Survey`: at which
baud and API mode the radio answered, its AT settings, the nodes ND discovered and what each
sent while the doctor listened) and the settings the gateway runs with (`Wanted`), and returns
the problems, each one sentence that names the fault and its fix (the AT command and the XCTU
setting, or the gateway flag). An empty list means the setup is fine. `not_answering` is the
sentence `run` logs when its coordinator stays silent.

Pure: no port, no clock; the doctor's I/O lives in gateway/io/doctor.py. The rules know the XBee
ZB firmware numbering (VR: 21xx ZigBee Coordinator API, 23xx Router API, 20xx/22xx the AT
variants, 28xx/29xx end device; 40xx S2C and 10xx XBee 3, where CE=1 makes the coordinator)
and nothing of a particular vendor tool beyond naming XCTU's fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from gateway.core.coordinator import BAUD_CODES
from protocol import layout as L

__all__ = [
    "CODE_OF_BAUD",
    "NodeSurvey",
    "Survey",
    "Wanted",
    "diagnose",
    "firmware_function",
    "not_answering",
]

CODE_OF_BAUD = L.BAUD_CODES  # baud -> ATBD parameter (protocol/layout.py)
_FUNCTIONS = {
    0x20: "ZigBee Coordinator AT",
    0x21: "ZigBee Coordinator API",
    0x22: "ZigBee Router AT",
    0x23: "ZigBee Router API",
    0x28: "ZigBee End Device AT",
    0x29: "ZigBee End Device API",
}


def firmware_function(vr: int, ce: int | None = None) -> str:
    """The XBee firmware function set a VR value (and CE on one-image firmware) names."""
    family = vr >> 8
    if family in _FUNCTIONS:
        return _FUNCTIONS[family]
    if vr >> 12 in (0x1, 0x4):  # XBee 3 Zigbee (10xx), S2C (40xx): one image, CE picks the role
        if ce is None:
            return "Zigbee (CE unknown)"
        return "Zigbee, coordinator (CE=1)" if ce == 1 else "Zigbee, router (CE=0)"
    return f"unknown firmware VR={vr:04X}"


def is_coordinator(vr: int, ce: int | None) -> bool:
    family = vr >> 8
    if family in (0x20, 0x21):
        return True
    if family in _FUNCTIONS:
        return False
    return ce == 1 if vr >> 12 in (0x1, 0x4) else True  # unknown: do not claim a fault


@dataclass(frozen=True, slots=True)
class Wanted:
    """What the gateway is set up for: serial.baud and serial.api_mode."""

    baud: int = 115200
    api_mode: int = 2


@dataclass(slots=True)
class NodeSurvey:
    """One node found by ND, and what it sent while the doctor listened."""

    name: str
    address64: int
    address16: int
    db: int | None = None  # -dBm of the last hop (remote AT DB), None: it did not answer
    statuses: int = 0  # NodeStatus messages heard
    reports: int = 0  # DetectionReport messages heard
    other: int = 0  # other payloads (ranging, vision, unknown)
    firmware: str | None = None  # from its NodeStatus: "major.minor"
    camera: str | None = None  # from its NodeStatus: pixy_type named

    @property
    def heard(self) -> bool:
        return bool(self.statuses or self.reports or self.other)


@dataclass(slots=True)
class Survey:
    """What the doctor found on one port."""

    port: str
    baud: int | None = None  # the rate the radio answered at (None: nothing answered)
    api_mode: int | None = None  # 0 transparent, 1 or 2 API
    garbage: bool = False  # bytes arrived but never formed an answer, at every rate tried
    settings: dict[str, int] = field(default_factory=dict)  # AT name -> value
    node_identifier: str | None = None  # NI
    nodes: list[NodeSurvey] | None = None  # None: discovery not run
    listened_s: float = 0.0
    unknown_senders: int = 0  # RF data from addresses ND did not list


def _api_fix(want: Wanted) -> str:
    return (
        f"ATAP{want.api_mode} then ATWR (XCTU: AP API Enable = "
        f"{'API enabled with escaping [2]' if want.api_mode == 2 else 'API enabled [1]'})"
    )


def diagnose(s: Survey, want: Wanted) -> list[str]:
    """The problems of a survey, one sentence each with its fix; [] when all is well."""
    if s.baud is None or s.api_mode is None:
        what = (
            "bytes arrive but never form an XBee answer"
            if s.garbage
            else "nothing came back at all"
        )
        return [
            f"no XBee answered on {s.port} at any rate from 9600 to 230400 baud, in API or "
            f"transparent mode ({what}): check that this is the coordinator's adapter (see the "
            "ports listed above), that the radio is seated and powered, and pass its port with "
            "--serial"
        ]
    out: list[str] = []
    bd = s.settings.get("BD")
    if s.baud != want.baud:
        code = CODE_OF_BAUD.get(want.baud, want.baud)
        out.append(
            f"the coordinator's UART runs at {s.baud} baud (BD={CODE_OF_BAUD.get(s.baud, '?')}) "
            f"but the gateway opens the port at {want.baud}: set ATBD{code:X} then ATWR (XCTU: "
            f"BD Interface Data Rate = {want.baud}), or `wmsn-gateway doctor --fix`, or run the "
            f"gateway with --baud {s.baud}"
        )
    if s.api_mode == 0:
        out.append(
            "the coordinator is in transparent mode (AP=0) and sends no API frames: set "
            f"{_api_fix(want)}, or `wmsn-gateway doctor --fix`"
        )
        return out  # nothing more can be read in transparent mode
    if s.api_mode != want.api_mode:
        out.append(
            f"the coordinator runs API mode AP={s.api_mode} but the gateway is configured for "
            f"AP={want.api_mode}: set {_api_fix(want)}, or `wmsn-gateway doctor --fix`, or run "
            f"the gateway with --api-mode {s.api_mode}"
        )
    vr, ce = s.settings.get("VR"), s.settings.get("CE")
    if vr is not None and not is_coordinator(vr, ce):
        if vr >> 12 in (0x1, 0x4):
            fix = "set ATCE1 then ATWR (XCTU: CE Device Role = Form Network [1])"
        else:
            fix = (
                "load the 'ZigBee Coordinator API' function set in XCTU (Update firmware; "
                "an S2C or XBee 3 takes ATCE1 instead)"
            )
        out.append(
            f"the radio runs {firmware_function(vr, ce)} firmware (VR={vr:04X}), not a "
            f"coordinator, so it forms no network for the nodes: {fix}"
        )
        return out  # a router's network view says nothing about the nodes
    if bd is not None and BAUD_CODES.get(bd, bd) != s.baud:
        out.append(
            f"the coordinator reports BD={bd} ({BAUD_CODES.get(bd, bd)} baud) but answered at "
            f"{s.baud}: a setting changed without AC or WR; send ATAC and ATWR"
        )
    if s.nodes is None:
        return out
    if not s.nodes:
        pan = s.settings.get("ID")
        nj = s.settings.get("NJ")
        join = (
            "the coordinator does not allow joining (NJ=0): set ATNJFF then ATWR (XCTU: NJ Node "
            "Join Time = FF)"
            if nj == 0
            else f"power the nodes and check that their radios have ID={pan or 0:X} (ATID"
            f"{pan or 0:X}, XCTU: ID PAN ID) and router firmware"
        )
        out.append(f"no node has joined the coordinator's network (ND found none): {join}")
        return out
    listened = f"{s.listened_s:.0f} s"
    for n in s.nodes:
        if not n.heard:
            out.append(
                f"node {n.name} ({n.address64:016X}) has joined but sent nothing in {listened}: "
                "put the XBee shield's serial switch on XBEE (not USB), check that the sketch "
                "is flashed (make -C firmware/arduino upload) and that the node's radio runs "
                "AP=2 at BD=7 (115200)"
            )
    return out


def not_answering(port: str, seconds: float, bytes_in: int, baud: int, api_mode: int) -> str:
    """`run`'s sentence for a coordinator that has not answered its AT queries."""
    seen = (
        f"{bytes_in} bytes arrived but none formed an answer, the mark of a wrong baud rate or "
        "transparent mode (AP=0)"
        if bytes_in
        else "nothing arrived at all"
    )
    return (
        f"the coordinator on {port} has not answered in {seconds:.0f} s ({seen}): run "
        f"`wmsn-gateway doctor --serial {port}`, which finds its baud and mode; the gateway "
        f"expects AP={api_mode} at {baud} baud (ATAP{api_mode}, ATBD"
        f"{CODE_OF_BAUD.get(baud, baud):X}, ATWR)"
    )
