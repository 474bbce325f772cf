"""`wmsn-gateway run`: the gateway beside a real XBee coordinator (or the emulator).

With `--serial emulator` the emulator is a child process on a pty (gateway/emulator/process.py);
when it dies the gateway stops with one sentence and exit code 1 (it is not restarted, and its
recycled /dev/pts/N is never reopened).
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

from gateway.commands import CommandError
from gateway.commands.common import add_gateway_options, open_emulator, serve, settings_from_args
from gateway.io.serial import SerialPortError, check_port


def register(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser(
        "run",
        help="run the gateway on a serial port",
        description="Read the XBee coordinator on a serial port, keep the nodes in sync, fuse "
        "poses, and serve them over REST and WebSocket.",
    )
    add_gateway_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    port = settings.serial.port
    if port is None:
        from gateway.io.doctor import no_port_configured

        raise CommandError(no_port_configured())
    emulator = None
    if port == "emulator":
        emulator = open_emulator(settings)
        port = emulator.path
    try:
        check_port(port)
    except SerialPortError as exc:
        raise CommandError(str(exc)) from None
    try:
        serve(settings, port, port_check=emulator.problem if emulator is not None else None)
    finally:
        if emulator is not None:
            emulator.close()
    return 0
