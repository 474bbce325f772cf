"""The emulator on a real pseudo-terminal, in real time.

`run_pty` opens a pty pair with os.openpty, puts it in raw mode, prints the slave's path on the
first line of stdout and then maps wall-clock time to simulated time (sim = monotonic - start):
bytes a program writes to the slave are handed to `Emulator.write` at the simulated instant they
were read, and whatever the coordinator outputs is written to the master when its simulated
time has come. It is the same `Emulator` as in fast mode, so given the same inbound bytes at
the same simulated times it produces the same bytes.

Output the other side does not read is kept (never dropped) until the pty accepts it. Stops
after `duration_s` (None: until SIGINT/SIGTERM, or until `stop` is set when it runs in a thread).
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import signal
import sys
import threading
import time
import tty
from typing import TextIO

from gateway.emulator.engine import Emulator
from gateway.io.capture import CaptureWriter


class PtyLink:
    """A raw pty pair; `path` is what a program opens (like /dev/ttyUSB0)."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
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
    link = link or PtyLink()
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
            _collect(emu, now_us, pending, capture)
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
                    _collect(emu, t, pending, capture)  # output up to now comes before the input
                    if capture is not None:
                        capture.write("tx", data)
                    emu.write(data, t)
    except KeyboardInterrupt:
        pass
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
        link.close()


def _collect(emu: Emulator, t_us: int, pending: bytearray, capture: CaptureWriter | None) -> None:
    for _, chunk in emu.advance_chunks(t_us):
        pending += chunk
        if capture is not None:
            capture.write("rx", chunk)
