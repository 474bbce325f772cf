"""The emulator on a real pseudo-terminal, in real time.

`run_pty` opens a pty pair with os.openpty, puts it in raw mode, prints the slave's path on the
first line of stdout and then maps wall-clock time to simulated time (sim = monotonic - start):
bytes a program writes to the slave are handed to `Emulator.write` at the simulated instant they
were read, and whatever the coordinator outputs is written to the master when its simulated
time has come. It is the same `Emulator` as in fast mode, so given the same inbound bytes at
the same simulated times it produces the same bytes.

Output the other side does not read is kept (never dropped) until the pty accepts it. Stops
after `duration_s` (None: until SIGINT/SIGTERM, or until `stop` is set when it runs in a thread).

The baud rate is honoured as a real UART would: the pty starts at the coordinator's rate, and
whenever the program on the slave side has set another (tcsetattr, which pyserial does when it
opens the port) both directions are resampled by `uart_resample`: the bytes become what a
receiver at one rate reads of a line driven at the other, i.e. garbage, which is what a
gateway opened at 115200 baud sees of a factory-fresh 9600-baud XBee. Only the standard rates
termios names are understood; at any other rate nothing gets through.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import signal
import sys
import termios
import threading
import time
import tty
from typing import TextIO

from gateway.emulator.engine import Emulator
from gateway.io.capture import CaptureWriter

_SPEEDS = {
    getattr(termios, f"B{b}"): b
    for b in (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400)
}


def uart_resample(data: bytes, tx_baud: int, rx_baud: int) -> bytes:
    """What a UART receiving at `rx_baud` reads of `data` sent back to back at `tx_baud`.

    8N1 framing: the line idles high; each byte is a low start bit, eight data bits (least
    significant first) and a high stop bit. The receiver waits for the line to be low, samples
    the middle of each of its own bit times, and delivers 0x00 for a byte whose stop bit it
    finds low (a framing error, as Linux's n_tty does without PARMRK). Equal rates: `data`.
    """
    if tx_baud == rx_baud or not data:
        return data
    bits: list[int] = []
    for b in data:
        bits.append(0)
        bits.extend((b >> i) & 1 for i in range(8))
        bits.append(1)
    # time in ticks of 1 / (tx_baud * rx_baud) s: a sent bit lasts rx_baud ticks, a received
    # bit tx_baud ticks; integers, so the result does not depend on rounding.
    sent, recv = rx_baud, tx_baud
    end = len(bits) * sent
    out = bytearray()
    t = 0
    while True:
        k = t // sent  # first sent bit at or after t that is low: a start bit
        while k < len(bits) and bits[k] == 1:
            k += 1
        if k >= len(bits):
            return bytes(out)
        start = max(t, k * sent)
        value = 0
        for i in range(8):
            at = start + (2 * i + 3) * recv // 2
            value |= (bits[at // sent] if at < end else 1) << i
        stop_at = start + 19 * recv // 2
        stop = bits[stop_at // sent] if stop_at < end else 1
        out.append(value if stop else 0)
        t = stop_at


def slave_baud(fd: int) -> int | None:
    """The rate the program on the pty's slave side has set (None: not a standard rate)."""
    return _SPEEDS.get(termios.tcgetattr(fd)[5])


class PtyLink:
    """A raw pty pair; `path` is what a program opens (like /dev/ttyUSB0). The slave starts at
    `baud`, so a program that opens it without setting a rate reads it cleanly."""

    def __init__(self, baud: int = 115200) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        speed = {b: c for c, b in _SPEEDS.items()}.get(baud)
        if speed is not None:
            attrs = termios.tcgetattr(self.slave)
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(self.slave, termios.TCSANOW, attrs)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def run_pty(
    emu: Emulator,
    duration_s: float | None = None,
    out: TextIO = sys.stdout,
    capture: CaptureWriter | None = None,
    link: PtyLink | None = None,
    stop_event: threading.Event | None = None,
) -> None:
    link = link or PtyLink(emu.coordinator.baud)
    print(link.path, file=out, flush=True)
    stop = False

    def _stop(*_: object) -> None:
        nonlocal stop
        stop = True

    in_main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _stop) if in_main else None
    start = time.monotonic_ns()
    pending = bytearray()
    try:
        while not stop and not (stop_event is not None and stop_event.is_set()):
            now_us = (time.monotonic_ns() - start) // 1000
            if duration_s is not None and now_us >= duration_s * 1e6:
                break
            _collect(emu, now_us, pending, capture, link)
            if pending:
                try:
                    n = os.write(link.master, pending)
                    del pending[:n]
                except BlockingIOError:
                    pass
            wake = [emu.next_event_us(), emu.next_output_us()]
            nxt = min((w for w in wake if w is not None), default=now_us + 100_000)
            timeout = max(0.0, min(0.05, (nxt - now_us) / 1e6))
            if pending:
                timeout = min(timeout, 0.002)
            r, _, _ = select.select([link.master], [], [], timeout)
            if r:
                try:
                    data = os.read(link.master, 4096)
                except OSError as exc:
                    if exc.errno in (errno.EIO, errno.EAGAIN):
                        continue
                    raise
                if data:
                    t = (time.monotonic_ns() - start) // 1000
                    _collect(emu, t, pending, capture, link)  # output up to now comes first
                    if capture is not None:
                        capture.write("tx", data)
                    emu.write(_at_rate(data, slave_baud(link.slave), emu, t, inbound=True), t)
    except KeyboardInterrupt:
        pass
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
        link.close()


def _collect(
    emu: Emulator, t_us: int, pending: bytearray, capture: CaptureWriter | None, link: PtyLink
) -> None:
    chunks = emu.advance_chunks(t_us)
    if not chunks:
        return
    rate = slave_baud(link.slave)
    for t, chunk in chunks:
        chunk = _at_rate(chunk, rate, emu, t, inbound=False)
        pending += chunk
        if capture is not None:
            capture.write("rx", chunk)


def _at_rate(data: bytes, other: int | None, emu: Emulator, t_us: int, inbound: bool) -> bytes:
    """`data` as the receiving side reads it, the slave's program running at `other` baud."""
    own = emu.coordinator.baud_at(t_us)
    if other == own:
        return data
    if other is None:
        return b""  # an odd rate: not modelled; nothing gets through
    return uart_resample(data, other, own) if inbound else uart_resample(data, own, other)
