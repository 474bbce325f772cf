"""Opening a serial port with pyserial, with an error a user can act on.

`open_serial(port, baud)` accepts a device path (/dev/ttyUSB0, a pty from `wmsn-gateway
emulate`) or a pyserial URL (loop://, socket://host:port, spy://...). When the port does not
exist or cannot be opened, `SerialPortError` says so in one sentence and lists the ports that
do exist (serial.tools.list_ports), so `--serial /dev/ttyUSB1` after a re-enumeration is easy
to fix.
"""

from __future__ import annotations

import serial
from serial.tools import list_ports


class SerialPortError(OSError):
    """The port could not be opened; the message lists the ports that exist."""


def available_ports() -> list[str]:
    return sorted(p.device for p in list_ports.comports())


def describe_ports() -> str:
    ports = available_ports()
    return "existing ports: " + ", ".join(ports) if ports else "no serial ports were found"


def open_serial(port: str, baud: int = 115200, timeout: float | None = 0.1) -> serial.Serial:
    try:
        return serial.serial_for_url(port, baudrate=baud, timeout=timeout, exclusive=None)
    except (serial.SerialException, OSError, ValueError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise SerialPortError(
            f"cannot open serial port {port!r} ({reason}); {describe_ports()}"
        ) from None
