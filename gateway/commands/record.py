"""`wmsn-gateway record --serial PORT --out FILE`: record a live port into a capture file."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from gateway.commands import CommandError
from gateway.io.capture import CaptureWriter
from gateway.io.serial import SerialPortError, open_serial


def register(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser(
        "record",
        help="record every chunk read from a serial port into a capture file",
        description="Record a live serial port (the XBee coordinator) into a capture file "
        "(docs/emulator.md); each chunk is appended and flushed at once, so the file survives "
        "a crash. Stop with Ctrl-C.",
    )
    p.add_argument("--serial", required=True, metavar="PORT", help="device path or pyserial URL")
    p.add_argument("--out", required=True, metavar="FILE", help="capture file to write")
    p.add_argument("--baud", type=int, default=115200, help="baud rate (default 115200)")
    p.add_argument(
        "--api-mode", type=int, choices=(1, 2), default=2, help="the coordinator's AP (default 2)"
    )
    p.add_argument(
        "--latency-timer-ms",
        type=float,
        default=None,
        help="the USB adapter's latency timer, kept in the capture for replay's latency model "
        "(FTDI adapters: 16 unless changed; default: not recorded, replay then uses 0)",
    )
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.latency_timer_ms is not None and not 0 <= args.latency_timer_ms <= 255:
        raise CommandError(f"--latency-timer-ms must be 0..255, got {args.latency_timer_ms:g}")
    try:
        port = open_serial(args.serial, args.baud)
    except SerialPortError as exc:
        raise CommandError(str(exc)) from None
    # what replay reads back to run the pipeline as live (gateway/pipeline_config.py)
    meta: dict[str, Any] = {
        "source": "record",
        "port": args.serial,
        "baud": args.baud,
        "api_mode": args.api_mode,
    }
    if args.latency_timer_ms is not None:
        meta["latency_timer_ms"] = args.latency_timer_ms
    n = 0
    try:
        with port, CaptureWriter(args.out, meta) as cap:
            end = None if args.duration is None else time.monotonic() + args.duration
            while end is None or time.monotonic() < end:
                data = port.read(max(1, port.in_waiting or 1))
                if data:
                    cap.write("rx", data)
                    n += len(data)
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        raise CommandError(f"recording stopped: {exc}") from None
    print(f"recorded {n} bytes to {args.out}", file=sys.stderr)
    return 0
