"""What the commands that run the live gateway share: its options and how it is served.

- `add_gateway_options(parser)`: the flags of `run` and `demo`; each overrides the config file
  and the WMSN_* variables (gateway/config.py). Choices come from the extension points'
  registries (fusion methods: gateway/geometry/triangulation.py METHODS; sync modes:
  gateway/core/timesync.py SyncMode).
- `settings_from_args(args)`: the Settings they give, or `CommandError` in one sentence.
- `serve(settings, port)`: the service until SIGINT/SIGTERM (or `duration`), with the errors
  a user can fix (cameras file, serial port, HTTP port) as `CommandError`.
- `open_emulator(settings)`: the emulator process of `--serial emulator`.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, get_args

from pydantic import ValidationError

from gateway.commands import CommandError
from gateway.config import Settings, load_settings
from gateway.core.timesync import SyncMode
from gateway.emulator.process import EmulatorProcess, EmulatorStartError, start_emulator
from gateway.geometry.triangulation import METHODS

if TYPE_CHECKING:
    from gateway.service import GatewayService

__all__ = ["add_gateway_options", "open_emulator", "serve", "settings_from_args"]


def add_gateway_options(p: argparse.ArgumentParser) -> None:
    """Flags shared by `run` and `demo`; each overrides the config file and WMSN_* variables."""
    defaults = Settings.model_construct()
    p.add_argument(
        "--config", type=Path, help="TOML configuration file (see deploy/wmsn-gateway.toml)"
    )
    p.add_argument("--serial", dest="serial_port", help="serial port, pyserial URL, or 'emulator'")
    p.add_argument(
        "--baud", type=int, help=f"coordinator baud rate (default {defaults.serial.baud})"
    )
    p.add_argument(
        "--api-mode",
        type=int,
        choices=(1, 2),
        help=f"coordinator AP setting (default {defaults.serial.api_mode})",
    )
    p.add_argument(
        "--sync",
        choices=get_args(SyncMode),
        help=f"time-sync scheme (default {defaults.sync.mode})",
    )
    p.add_argument(
        "--beacons",
        choices=("broadcast", "unicast"),
        help="one broadcast beacon per round, or one per node (default: broadcast in fine "
        "mode, unicast in coarse mode)",
    )
    p.add_argument("--cameras", type=Path, help="CAMERAS.json from `calibrate cameras`")
    p.add_argument("--method", choices=METHODS, help=f"fusion method (default {defaults.method})")
    p.add_argument("--db", type=Path, help="SQLite file for results")
    p.add_argument(
        "--capture-dir", type=Path, help="record every byte of the port into this folder"
    )
    p.add_argument("--host", help=f"HTTP bind address (default {defaults.http.host})")
    p.add_argument("--port", type=int, help=f"HTTP port (default {defaults.http.port})")
    p.add_argument("--log-level", help="DEBUG, INFO, WARNING, ERROR")
    p.add_argument(
        "--mqtt",
        metavar="HOST[:PORT]",
        help="publish poses and node state to this MQTT broker (docs/mqtt.md)",
    )


def settings_from_args(args: argparse.Namespace) -> Settings:
    overrides = {
        "serial.port": args.serial_port,
        "serial.baud": args.baud,
        "serial.api_mode": args.api_mode,
        "sync.mode": args.sync,
        "sync.broadcast": None if args.beacons is None else args.beacons == "broadcast",
        "cameras": args.cameras,
        "method": args.method,
        "database": args.db,
        "capture_dir": args.capture_dir,
        "http.host": args.host,
        "http.port": args.port,
        "log_level": args.log_level,
    }
    if args.mqtt:
        host, _, port = args.mqtt.rpartition(":") if ":" in args.mqtt else (args.mqtt, "", "")
        if port and not port.isdigit():
            raise CommandError(f"--mqtt wants HOST or HOST:PORT, got {args.mqtt!r}")
        overrides.update({"mqtt.enabled": True, "mqtt.host": host})
        if port:
            overrides["mqtt.port"] = int(port)
    try:
        return load_settings(args.config, **overrides)
    except FileNotFoundError as exc:
        raise CommandError(str(exc)) from None
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise CommandError(f"bad setting {where}: {first['msg']}") from None


def open_emulator(settings: Settings) -> EmulatorProcess:
    """The emulator of `--serial emulator` (the configured scenario) on a pty."""
    try:
        return start_emulator(settings)
    except EmulatorStartError as exc:
        raise CommandError(str(exc)) from None


def serve(
    settings: Settings,
    port: str,
    on_started: Callable[[GatewayService], None] | None = None,
    duration: float | None = None,
) -> GatewayService:
    """Run the service until SIGINT/SIGTERM or `duration` seconds; returns the service."""
    # imported here: every command's parser is built at start, and only these two commands
    # need the web server, MQTT and the rest of the service
    import serial

    from gateway.calibration.camera_files import CameraFileError
    from gateway.service import GatewayService

    try:
        service = GatewayService(settings, port=port)
    except CameraFileError as exc:
        raise CommandError(f"cannot use the cameras file: {exc}") from None
    except OSError as exc:
        raise CommandError(f"cannot open {exc.filename}: {exc.strerror}") from None

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if duration is not None:
            loop.call_later(duration, stop.set)
        task = asyncio.create_task(service.run(stop))
        if on_started is not None:
            loop.call_later(0.5, on_started, service)
        await task

    try:
        asyncio.run(main())
    except serial.SerialException as exc:
        raise CommandError(f"cannot open serial port {port}: {exc}") from None
    except OSError as exc:
        raise CommandError(f"cannot start the HTTP server: {exc}") from None
    return service
