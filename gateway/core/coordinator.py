"""What the gateway knows of its own XBee coordinator: queried at start, checked, shown in health.

At start (and after the port comes back) the gateway asks the coordinator for the settings the
data path depends on, with 0x08 AT Command frames, and reads the 0x88 answers:

    AP  API mode (must equal the gateway's api_mode, or frames with escaped bytes are lost)
    AO  API options (0: 0x90 frames, 1: 0x91; the gateway reads both)
    BD  interface baud rate (should equal the configured baud)
    SH SL  the coordinator's 64-bit address       ID  PAN id       CH  channel
    VR HV  firmware and hardware versions         MY  16-bit address (0 for a coordinator)

Sans-IO like the rest of the core: `queries(now)` gives the frames to write, `on_response`
takes what came back; nothing here reads a clock or a port. Mismatches become `warnings`, one
sentence each, which /api/v1/health shows and the service logs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol import layout as L
from protocol.xbee import AtCommand, AtCommandResponse, AtStatus

__all__ = ["BAUD_CODES", "QUERIED", "CoordinatorInfo"]

QUERIED: tuple[bytes, ...] = (b"AP", b"AO", b"BD", b"SH", b"SL", b"MY", b"ID", b"CH", b"VR", b"HV")

BAUD_CODES = L.BAUD_RATES  # ATBD parameter -> baud (protocol/layout.py)

# Frame ids 0xF0..0xFE: apart from the beacons' ids (timesync counts up from 1), so an answer is
# never taken for another frame's.
_FIRST_ID = 0xF0


@dataclass(slots=True)
class CoordinatorInfo:
    api_mode: int  # what the gateway is configured for
    baud: int
    values: dict[str, int] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)  # command -> AT status name
    asked_at: float | None = None
    queries_sent: int = 0
    answers: int = 0
    # set by the service's watch (gateway/io/doctor.py RunMonitor) while no answer has come
    silence: str | None = None

    def queries(self, now: float) -> list[AtCommand]:
        """The AT queries to write now (a fresh round: earlier answers are kept until replaced)."""
        self.asked_at = now
        self.queries_sent += len(QUERIED)
        return [AtCommand(_FIRST_ID + i, cmd) for i, cmd in enumerate(QUERIED)]

    def on_response(self, frame: AtCommandResponse) -> bool:
        """Take a 0x88 answer to one of our queries; False when it is not one of ours."""
        i = frame.frame_id - _FIRST_ID
        if not 0 <= i < len(QUERIED) or frame.command != QUERIED[i]:
            return False
        name = frame.command.decode("ascii")
        self.answers += 1
        if frame.status != AtStatus.OK:
            try:
                self.errors[name] = AtStatus(frame.status).name
            except ValueError:
                self.errors[name] = f"status 0x{frame.status:02X}"
            return True
        self.errors.pop(name, None)
        self.values[name] = int.from_bytes(frame.data, "big") if frame.data else 0
        return True

    @property
    def address64(self) -> int | None:
        if "SH" in self.values and "SL" in self.values:
            return (self.values["SH"] << 32) | self.values["SL"]
        return None

    @property
    def warnings(self) -> list[str]:
        out = [self.silence] if self.silence and not self.values else []
        ap = self.values.get("AP")
        if ap is not None and ap != self.api_mode:
            hint = "ATAP2 in XCTU" if self.api_mode == 2 else f"ATAP{self.api_mode}"
            out.append(
                f"the coordinator runs API mode AP={ap} but the gateway is configured for "
                f"AP={self.api_mode}: set {hint} on the radio or --api-mode {ap} on the gateway"
            )
        bd = self.values.get("BD")
        if bd is not None:
            baud = BAUD_CODES.get(bd, bd)
            if baud != self.baud:
                out.append(
                    f"the coordinator's interface runs at BD={bd} ({baud} baud) but the port is "
                    f"opened at {self.baud} baud"
                )
        if self.values.get("MY", 0) != 0:
            out.append(
                f"the radio's 16-bit address is 0x{self.values['MY']:04X}, not 0x0000: it is not "
                "a coordinator (CE=1 / coordinator firmware)"
            )
        out.extend(f"AT{cmd} query failed: {status}" for cmd, status in sorted(self.errors.items()))
        return out

    def state(self) -> dict[str, object]:
        """The /api/v1/health view."""
        a64 = self.address64
        v = self.values
        return {
            "status": "answering" if v else ("not answering" if self.silence else "asked"),
            "answered": bool(v),
            "address64": f"{a64:016X}" if a64 is not None else None,
            "api_mode": v.get("AP"),
            "api_options": v.get("AO"),
            "baud": BAUD_CODES.get(v["BD"], v["BD"]) if "BD" in v else None,
            "pan_id": f"{v['ID']:016X}" if "ID" in v else None,
            "channel": v.get("CH"),
            "firmware": f"{v['VR']:04X}" if "VR" in v else None,
            "hardware": f"{v['HV']:04X}" if "HV" in v else None,
            "warnings": self.warnings,
        }
