"""The serial transport: opening a port, listing the ports that exist, and the live link.

- `open_serial(port, baud)` opens a device path (/dev/ttyUSB0, a pty from `wmsn-gateway
  emulate`) or a pyserial URL (loop://, socket://host:port, spy://...) for one-shot use
  (`record`). When it cannot, `SerialPortError` says so in one sentence and lists the ports
  that do exist (serial.tools.list_ports), so `--serial /dev/ttyUSB1` after a re-enumeration
  is easy to fix. `check_port(port)` gives the same sentence before anything is opened.
- `SerialLink` is the gateway's link: a reader thread blocking on the port, handing every
  chunk with its receive time to a callback; writes from any thread under a lock; the port
  opened exclusively (a second gateway on the same port fails instead of stealing bytes); and
  when the port goes away (USB unplugged, ttyUSB0 re-enumerated) it is closed and reopened
  every `reconnect_s` until it is back, each time only after `reopen_check()` (when given)
  said the path is still the one to open (a pty's /dev/pts/N is recycled once its owner is
  gone). `stats()` is its state for health.

Not here: what the bytes mean (protocol.xbee) and what happens to them (gateway.service).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import serial
from serial.tools import list_ports

log = logging.getLogger("wmsn.serial")

__all__ = [
    "SerialLink",
    "SerialLinkStats",
    "SerialPortError",
    "available_ports",
    "check_port",
    "describe_ports",
    "open_serial",
]


class SerialPortError(OSError):
    """The port could not be opened; the message lists the ports that exist."""


def available_ports() -> list[str]:
    return sorted(p.device for p in list_ports.comports())


def describe_ports() -> str:
    ports = available_ports()
    return "existing ports: " + ", ".join(ports) if ports else "no serial ports were found"


def check_port(port: str) -> None:
    """`SerialPortError` naming the ports that do exist when device `port` does not (URLs
    such as socket://... are not checked: pyserial says what is wrong with them on open)."""
    if "://" in port or Path(port).exists():
        return
    found = available_ports()
    listing = ", ".join(found) if found else "none found"
    raise SerialPortError(f"serial port {port} does not exist (ports present: {listing})")


def open_serial(port: str, baud: int = 115200, timeout: float | None = 0.1) -> serial.Serial:
    try:
        return serial.serial_for_url(port, baudrate=baud, timeout=timeout, exclusive=None)
    except (serial.SerialException, OSError, ValueError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise SerialPortError(
            f"cannot open serial port {port!r} ({reason}); {describe_ports()}"
        ) from None


@dataclass(frozen=True, slots=True)
class SerialLinkStats:
    """The link's state at one instant (an immutable copy, safe to read on any thread)."""

    port: str
    connected: bool
    reconnects: int  # times the port came back after it was lost
    last_error: str | None  # why it was last lost or could not be reopened
    bytes_in: int
    bytes_out: int


class SerialLink:
    """A serial port read by a thread; reopens the port when it goes away.

    `on_chunk(rx_ns, data)` runs on the reader thread for every chunk read, `rx_ns` from
    `clock()` taken right after the read returned. `start()` opens the port (raising
    serial.SerialException when it cannot) and starts the thread; `close()` stops both."""

    def __init__(
        self,
        port: str,
        baud: int,
        rtscts: bool,
        reconnect_s: float,
        on_chunk: Callable[[int, bytes], None],
        clock: Callable[[], int],
        reopen_check: Callable[[], str | None] | None = None,
    ) -> None:
        self.port, self.baud, self.rtscts, self.reconnect_s = port, baud, rtscts, reconnect_s
        self._reopen_check = reopen_check  # None: the path may be reopened; else why not
        self._on_chunk = on_chunk
        self._clock = clock
        self._serial: serial.Serial | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="serial-reader", daemon=True)
        self._write_lock = threading.Lock()
        self.connected = False
        self.reconnects = 0
        self.last_error: str | None = None
        self.bytes_in = 0
        self.bytes_out = 0

    def start(self) -> None:
        self._open()
        self._thread.start()

    def _open(self) -> None:
        self._serial = serial.serial_for_url(
            self.port, baudrate=self.baud, rtscts=self.rtscts, timeout=0.05, exclusive=True
        )
        self.connected = True
        self.last_error = None

    def alive(self) -> bool:
        return self._thread.is_alive()

    def stats(self) -> SerialLinkStats:
        return SerialLinkStats(
            self.port,
            self.connected,
            self.reconnects,
            self.last_error,
            self.bytes_in,
            self.bytes_out,
        )

    def _run(self) -> None:
        while not self._stop.is_set():
            ser = self._serial
            if ser is None:
                if self._stop.wait(self.reconnect_s):
                    return
                refused = self._reopen_check() if self._reopen_check is not None else None
                if refused is not None:
                    if self.last_error != refused:
                        log.error("not reopening %s: %s", self.port, refused)
                    self.last_error = refused
                    continue
                try:
                    self._open()
                    self.reconnects += 1
                    log.warning("serial port %s is back", self.port)
                except (serial.SerialException, OSError) as exc:
                    self.last_error = str(exc)
                continue
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                log.error("serial port %s failed: %s; reopening", self.port, exc)
                self._drop(str(exc))
                continue
            if data:
                self.bytes_in += len(data)
                self._on_chunk(self._clock(), data)

    def _drop(self, reason: str) -> None:
        self.connected = False
        self.last_error = reason
        ser, self._serial = self._serial, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def write(self, data: bytes) -> bool:
        """Write `data`; False (and the port dropped for reopening) when that failed."""
        ser = self._serial
        if ser is None:
            return False
        with self._write_lock:
            try:
                ser.write(data)
            except (serial.SerialException, OSError) as exc:
                self._drop(str(exc))
                return False
        self.bytes_out += len(data)
        return True

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._drop("closed")
