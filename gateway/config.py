"""Gateway configuration: a TOML file, overridden by WMSN_* variables, overridden by flags.

Every option has a default that works with the emulator. The file is read from the path
given with `--config`, else from `$WMSN_CONFIG`, else none is read. Nested sections use a
double underscore in environment variables: `WMSN_HTTP__PORT=8080`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)


class SerialSettings(BaseModel):
    port: str = Field(
        default="emulator",
        description="serial device (prefer /dev/serial/by-id/...), a pyserial URL such as "
        "socket://host:port, or 'emulator' to start the built-in emulator on a pty",
    )
    baud: int = Field(default=115200, description="UART baud rate of the coordinator (XBee BD)")
    api_mode: Literal[1, 2] = Field(default=2, description="XBee AP setting of the coordinator")
    rtscts: bool = Field(default=False, description="hardware flow control")
    reconnect_s: float = Field(
        default=2.0, description="wait between attempts to reopen a lost port"
    )


class SyncSettings(BaseModel):
    mode: Literal["coarse", "fine"] = Field(
        default="fine", description="time-sync scheme (SPEC.md 5)"
    )
    period_s: float = Field(default=5.0, description="interval between sync beacons")
    broadcast: bool = Field(
        default=False, description="one broadcast beacon instead of one per node"
    )


class HttpSettings(BaseModel):
    host: str = Field(default="127.0.0.1", description="address the REST/WebSocket server binds")
    port: int = Field(default=8080, description="TCP port of the REST/WebSocket server")
    token: str | None = Field(default=None, description="bearer token required by the API when set")


class Settings(BaseSettings):
    """All options of `wmsn-gateway run` and `demo`."""

    model_config = SettingsConfigDict(env_prefix="WMSN_", env_nested_delimiter="__", extra="forbid")

    serial: SerialSettings = Field(default_factory=SerialSettings)
    sync: SyncSettings = Field(default_factory=SyncSettings)
    http: HttpSettings = Field(default_factory=HttpSettings)
    scenario: str = Field(
        default="paper-room1", description="emulator scenario when serial.port = emulator"
    )
    cameras: Path | None = Field(default=None, description="CAMERAS.json from `calibrate cameras`")
    method: Literal["ls", "rls", "ta", "taa", "robust"] = Field(
        default="robust", description="fusion"
    )
    database: Path = Field(
        default=Path("wmsn-gateway.sqlite3"), description="SQLite file of results"
    )
    capture_dir: Path | None = Field(default=None, description="write a capture of the port here")
    log_level: str = Field(default="INFO", description="logging level")

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        path = _CONFIG_PATH.get("path") or os.environ.get("WMSN_CONFIG")
        if path:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=Path(path)))
        return tuple(sources)


_CONFIG_PATH: dict[str, str | None] = {"path": None}


def load_settings(config_file: Path | None = None, **overrides: Any) -> Settings:
    """Settings from `config_file` (TOML), the environment, then `overrides` (flags).

    Nested overrides use dotted keys: `load_settings(None, **{"http.port": 9000})`.
    """
    if config_file is not None and not config_file.is_file():
        raise FileNotFoundError(f"config file {config_file} does not exist")
    _CONFIG_PATH["path"] = str(config_file) if config_file else None
    try:
        base = Settings()
    finally:
        _CONFIG_PATH["path"] = None
    data = base.model_dump()
    for key, value in overrides.items():
        if value is None:
            continue
        target = data
        *parents, leaf = key.split(".")
        for p in parents:
            target = target[p]
        target[leaf] = value
    return Settings.model_validate(data)
