"""`wmsn-gateway run`: the gateway beside a real XBee coordinator (or the emulator)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
from pathlib import Path
from typing import Any

from gateway.commands import CommandError


def add_gateway_options(p: argparse.ArgumentParser) -> None:
    """Flags shared by `run` and `demo`; each overrides the config file and WMSN_* variables."""
    p.add_argument(
        "--config", type=Path, help="TOML configuration file (see deploy/wmsn-gateway.toml)"
    )
    p.add_argument("--serial", dest="serial_port", help="serial port, pyserial URL, or 'emulator'")
    p.add_argument("--baud", type=int, help="coordinator baud rate (default 115200)")
    p.add_argument(
        "--api-mode", type=int, choices=(1, 2), help="coordinator AP setting (default 2)"
    )
    p.add_argument("--sync", choices=("coarse", "fine"), help="time-sync scheme (default fine)")
    p.add_argument(
        "--beacons",
        choices=("broadcast", "unicast"),
        help="one broadcast beacon per round, or one per node (default: broadcast in fine "
        "mode, unicast in coarse mode)",
    )
    p.add_argument("--cameras", type=Path, help="CAMERAS.json from `calibrate cameras`")
    p.add_argument("--method", choices=("ls", "rls", "ta", "taa", "robust"), help="fusion method")
    p.add_argument("--db", type=Path, help="SQLite file for results")
    p.add_argument(
        "--capture-dir", type=Path, help="record every byte of the port into this folder"
    )
    p.add_argument("--host", help="HTTP bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (default 8080)")
    p.add_argument("--log-level", help="DEBUG, INFO, WARNING, ERROR")
    p.add_argument(
        "--mqtt",
        metavar="HOST[:PORT]",
        help="publish poses and node state to this MQTT broker (docs/mqtt.md)",
    )


def settings_from_args(args: argparse.Namespace) -> Any:
    from pydantic import ValidationError

    from gateway.config import load_settings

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


def register(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser(
        "run",
        help="run the gateway on a serial port",
        description="Read the XBee coordinator on a serial port, keep the nodes in sync, fuse "
        "poses, and serve them over REST and WebSocket.",
    )
    add_gateway_options(p)
    p.set_defaults(func=run)


def check_port(port: str) -> None:
    """A clear error naming the ports that do exist when `port` does not."""
    if "://" in port or port == "emulator" or Path(port).exists():
        return
    from serial.tools import list_ports

    found = [p.device for p in list_ports.comports()]
    listing = ", ".join(found) if found else "none found"
    raise CommandError(f"serial port {port} does not exist (ports present: {listing})")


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
        from gateway.commands.demo import start_emulator

        emulator, port = start_emulator(settings)
    check_port(port)
    try:
        serve(settings, port)
    finally:
        if emulator is not None:
            emulator.close()
    return 0


def serve(settings: Any, port: str, on_started: Any = None, duration: float | None = None) -> Any:
    """Run the service until SIGINT/SIGTERM or `duration` seconds; returns the service."""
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
