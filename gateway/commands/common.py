"""What the commands that run the live gateway share: its options and how it is served.

- `add_gateway_options(parser)`: the flags of `run` and `demo`; each overrides the config file
  and the WMSN_* variables (gateway/config.py). Choices come from the extension points'
  registries (fusion methods: gateway/geometry/triangulation.py METHODS; sync modes:
  gateway/core/timesync.py SyncMode).
- `settings_from_args(args)`: the Settings they give, or `CommandError` in one sentence;
  `load_user_settings` is the same for a command with flags of its own (`doctor`).
- `serve(settings, port)`: the service until SIGINT/SIGTERM (or `duration`), with the errors
  a user can fix (cameras file, serial port, HTTP port) as `CommandError`.
- `open_emulator(settings)`: the emulator process of `--serial emulator`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import re
import signal
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, get_args

from pydantic import ValidationError

from gateway.commands import CommandError
from gateway.config import Settings, load_settings
from gateway.core.timesync import SyncMode
from gateway.emulator.process import EmulatorProcess, EmulatorStartError, start_emulator
from gateway.geometry.triangulation import METHODS

if TYPE_CHECKING:
    from gateway.service import GatewayService

__all__ = [
    "add_gateway_options",
    "load_user_settings",
    "open_emulator",
    "serve",
    "settings_from_args",
]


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
    overrides: dict[str, Any] = {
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
    return load_user_settings(args.config, overrides)


def load_user_settings(config: Path | None, overrides: dict[str, Any]) -> Settings:
    """`load_settings` for a command: a setting the user got wrong (in the config file, a
    WMSN_* variable or a flag) is a `CommandError` naming the setting, where its value came
    from and what is wrong with it; a config file that is not TOML names the file, line and
    column. Every command that reads Settings reads them here."""
    env_file = os.environ.get("WMSN_CONFIG")
    path = config or (Path(env_file) if env_file else None)
    origin = f"config file {path}" + ("" if config or path is None else " (WMSN_CONFIG)")
    if path is not None and not path.is_file():
        raise CommandError(
            f"{origin} does not exist" if not path.exists() else f"{origin} is not a file"
        )
    try:
        return load_settings(config, **overrides)
    except tomllib.TOMLDecodeError as exc:
        raise CommandError(f"{origin} is not valid TOML: {_toml_reason(exc)}") from None
    except OSError as exc:
        raise CommandError(f"cannot read {origin}: {exc.strerror}") from None
    except ValidationError as exc:
        raise CommandError(_setting_error(exc, overrides, path)) from None


# the flag of each setting add_gateway_options sets (doctor's --baud and --api-mode too)
_FLAGS = {
    "serial.port": "--serial",
    "serial.baud": "--baud",
    "serial.api_mode": "--api-mode",
    "sync.mode": "--sync",
    "sync.broadcast": "--beacons",
    "cameras": "--cameras",
    "method": "--method",
    "database": "--db",
    "capture_dir": "--capture-dir",
    "http.host": "--host",
    "http.port": "--port",
    "log_level": "--log-level",
    "mqtt.host": "--mqtt",
    "mqtt.port": "--mqtt",
}


def _toml_reason(exc: tomllib.TOMLDecodeError) -> str:
    """tomllib's reason with its place: "Invalid value at line 2, column 1"."""
    return re.sub(r"\s*\(at (line \d+, column \d+|end of document)\)$", r" at \1", str(exc))


def _setting_error(exc: ValidationError, overrides: dict[str, Any], path: Path | None) -> str:
    """One sentence for the first bad setting: its dotted name, where the value came from
    (the flag, the WMSN_* variable or the config file) and pydantic's reason."""
    errors = exc.errors()
    first = errors[0]
    loc = [str(x) for x in first["loc"]]
    key = ".".join(loc)
    env = "WMSN_" + "__".join(loc).upper()
    if overrides.get(key) is not None:
        flag = _FLAGS.get(key)
        source = f"the flag {flag}" if flag else "the command line"
    elif any(name.upper() == env for name in os.environ):
        source = f"the environment variable {env}"
    elif path is not None:
        source = f"config file {path}"
    else:
        source = "the settings"
    if first["type"] == "extra_forbidden":
        reason = "no such setting (see deploy/wmsn-gateway.toml)"
    else:
        reason = re.sub(r"^(Value|Assertion) error, ", "", first["msg"])
        given = first.get("input")
        if given is not None and not isinstance(given, dict | list) and repr(given) not in reason:
            reason += f" (got {given!r})"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"bad setting {key} from {source}: {reason}{more}"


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
    port_check: Callable[[], str | None] | None = None,
) -> GatewayService:
    """Run the service until SIGINT/SIGTERM or `duration` seconds; returns the service.

    `port_check` (the emulator's `problem`) is asked every PORT_CHECK_S and before every
    reopen of the port: once it gives a reason the service stops and that sentence is a
    `CommandError` with exit code 1 (the port's owner is gone; the input was fine)."""
    # imported here: every command's parser is built at start, and only these two commands
    # need the web server, MQTT and the rest of the service
    import serial

    from gateway.calibration.camera_files import CameraFileError
    from gateway.io.capture import capture_folder_problem
    from gateway.service import GatewayService

    if settings.capture_dir is not None:
        problem = capture_folder_problem(settings.capture_dir)
        if problem is not None:
            raise CommandError(problem)
    try:
        service = GatewayService(settings, port=port, port_check=port_check)
    except CameraFileError as exc:
        raise CommandError(f"cannot use the cameras file: {exc}") from None
    except OSError as exc:
        raise CommandError(f"cannot open {exc.filename}: {exc.strerror}") from None

    lost: list[str | None] = []  # what port_check said when it stopped the service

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
        if port_check is not None:
            watch = asyncio.create_task(_watch_port(port_check, stop))
            await task
            watch.cancel()
            lost.append(watch.result() if watch.done() and not watch.cancelled() else None)
        else:
            await task

    try:
        asyncio.run(main())
    except serial.SerialException as exc:
        raise CommandError(f"cannot open serial port {port}: {exc}") from None
    except OSError as exc:
        raise CommandError(f"cannot start the HTTP server: {exc}") from None
    if lost and lost[0] is not None:
        raise CommandError(f"stopped: {lost[0]}", code=1)
    return service


PORT_CHECK_S = 0.5


async def _watch_port(port_check: Callable[[], str | None], stop: asyncio.Event) -> str | None:
    """Ask `port_check` until it gives a reason (then set `stop`) or `stop` is set."""
    while not stop.is_set():
        reason = port_check()
        if reason is not None:
            stop.set()
            return reason
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), PORT_CHECK_S)
    return None
