"""Gateway configuration: a TOML file, overridden by WMSN_* variables, overridden by flags.

Every option has a default that works with the emulator. The file is read from the path
given with `--config`, else from `$WMSN_CONFIG`, else none is read. Nested sections use a
double underscore in environment variables: `WMSN_HTTP__PORT=8080`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, SecretStr, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from gateway.core.timesync import SyncMode
from gateway.emulator.scenarios import SCENARIOS
from gateway.geometry.triangulation import DEFAULT_METHOD, Method

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")  # Python's logging levels


class SerialSettings(BaseModel):
    port: str | None = Field(
        default=None,
        description="serial device (prefer /dev/serial/by-id/...), a pyserial URL such as "
        "socket://host:port, or 'emulator' to start the built-in emulator on a pty; no "
        "default: `run` without one lists the ports",
    )
    baud: int = Field(
        default=115200, gt=0, description="UART baud rate of the coordinator (XBee BD)"
    )
    api_mode: Literal[1, 2] = Field(default=2, description="XBee AP setting of the coordinator")
    rtscts: bool = Field(default=False, description="hardware flow control")
    latency_timer_ms: float = Field(
        default=0.0,
        ge=0,
        le=255,
        description="the USB serial adapter's latency timer, for the time-sync latency model "
        "(docs/timesync.md): FTDI adapters default to 16 ms; 0 for a pty or a native UART",
    )
    reconnect_s: float = Field(
        default=2.0, description="wait between attempts to reopen a lost port"
    )


class SyncSettings(BaseModel):
    mode: SyncMode = Field(default="fine", description="time-sync scheme (SPEC.md 5)")
    period_s: float = Field(default=5.0, description="interval between sync beacons")
    broadcast: bool | None = Field(
        default=None,
        description="one broadcast beacon per round instead of one per node; unset: broadcast "
        "in fine mode (every node hears the same transmission, so the radio delay drops out of "
        "the spread between nodes, docs/timesync.md), unicast in coarse mode as the paper does",
    )

    @property
    def use_broadcast(self) -> bool:
        return self.mode == "fine" if self.broadcast is None else self.broadcast


class HttpSettings(BaseModel):
    host: str = Field(default="127.0.0.1", description="address the REST/WebSocket server binds")
    port: int = Field(
        default=8080, ge=1, le=65535, description="TCP port of the REST/WebSocket server"
    )
    token: str | None = Field(
        default=None,
        min_length=1,  # an empty token would let any WebSocket client in: refused, not "off"
        description="bearer token required by the API when set (not empty: leave it unset)",
    )
    max_body_bytes: int = Field(
        default=64 * 1024,
        ge=1024,
        description="largest request body accepted (413 above it, unread); the only body is "
        "POST /api/v1/nodemap's, under 100 bytes",
    )
    allowed_hosts: list[str] | None = Field(
        default=None,
        description="host names a request's Host (and a browser's Origin) may name; any IP "
        "address is accepted as Host. Unset: this host setting, localhost, 127.0.0.1, ::1 "
        "and, when bound beyond loopback, the machine's host name (and NAME.local); "
        '["*"] turns the check off (gateway/api/guards.py)',
    )


class MqttSettings(BaseModel):
    """The MQTT bridge (gateway/mqtt.py, docs/mqtt.md). Credentials come from the environment
    (`WMSN_MQTT__USERNAME`, `WMSN_MQTT__PASSWORD`) rather than the file."""

    enabled: bool = Field(default=False, description="publish events to an MQTT broker")
    host: str = Field(default="127.0.0.1", min_length=1, description="broker address")
    port: int = Field(default=1883, ge=1, le=65535, description="broker TCP port")
    topic_prefix: str = Field(default="wmsn", description="first level(s) of every topic")
    client_id: str | None = Field(
        default=None, description="MQTT client id; a random one when unset"
    )
    username: str | None = Field(default=None, description="broker user (WMSN_MQTT__USERNAME)")
    password: SecretStr | None = Field(
        default=None, description="broker password (WMSN_MQTT__PASSWORD)"
    )
    qos: Literal[0, 1, 2] = Field(default=1, description="QoS of every publication")
    retain: bool = Field(
        default=True, description="retain node state, health and the node map on the broker"
    )
    groups: bool = Field(default=False, description="also publish every closed view group")
    provisional: bool = Field(
        default=True,
        description="publish provisional poses too (with provisional_poses on): false sends "
        "only closed groups' poses",
    )
    keepalive_s: int = Field(default=30, ge=5, description="MQTT keepalive")
    reconnect_min_s: float = Field(
        default=1.0, gt=0, description="first wait before reconnecting; doubles per failure"
    )
    reconnect_max_s: float = Field(default=30.0, gt=0, description="longest wait between tries")
    queue_size: int = Field(
        default=1000, ge=1, description="events kept while the broker is slow or away"
    )
    state_interval_s: float = Field(
        default=5.0, gt=0, description="period of the retained health and node records"
    )

    @field_validator("topic_prefix")
    @classmethod
    def _check_prefix(cls, v: str) -> str:
        if not v or v.startswith("/") or v.endswith("/") or "//" in v:
            raise ValueError(f"topic prefix {v!r} must be non-empty levels joined by '/'")
        if any(c in v for c in "+#\x00"):
            raise ValueError(f"topic prefix {v!r} must not contain '+', '#' or NUL")
        return v

    @model_validator(mode="after")
    def _check_backoff(self) -> MqttSettings:
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError(
                f"reconnect_max_s ({self.reconnect_max_s}) is below "
                f"reconnect_min_s ({self.reconnect_min_s})"
            )
        return self


class RetentionSettings(BaseModel):
    """How long the store keeps poses and groups (gateway/io/store.py); the older go first."""

    max_age_days: float = Field(default=30.0, gt=0, description="delete rows older than this")
    max_size_mb: float = Field(
        default=1024.0, gt=0, description="then delete the oldest until the rows use at most this"
    )


class NodeMapSettings(BaseModel):
    """The live node map (docs/nodemap.md, "The live node map")."""

    auto: bool = Field(
        default=True,
        description="recompute the node map by itself as measurements arrive (false: only on "
        "POST /api/v1/nodemap)",
    )


class Settings(BaseSettings):
    """All options of `wmsn-gateway run` and `demo`."""

    model_config = SettingsConfigDict(env_prefix="WMSN_", env_nested_delimiter="__", extra="forbid")

    serial: SerialSettings = Field(default_factory=SerialSettings)
    sync: SyncSettings = Field(default_factory=SyncSettings)
    http: HttpSettings = Field(default_factory=HttpSettings)
    mqtt: MqttSettings = Field(default_factory=MqttSettings)
    scenario: str = Field(
        default="paper-room1",
        description="emulator scenario when serial.port = emulator "
        "(gateway/emulator/scenarios.py SCENARIOS)",
    )
    cameras: Path | None = Field(default=None, description="CAMERAS.json from `calibrate cameras`")
    method: Method = Field(
        default=DEFAULT_METHOD,
        description="fusion method (gateway/geometry/triangulation.py METHODS, docs/cameras.md)",
    )
    database: Path = Field(
        default=Path("wmsn-gateway.sqlite3"), description="SQLite file of results"
    )
    retention: RetentionSettings = Field(default_factory=RetentionSettings)
    nodemap: NodeMapSettings = Field(default_factory=NodeMapSettings)
    provisional_poses: bool = Field(
        default=True,
        description="also send a robot's pose on the WebSocket and MQTT as soon as two views "
        "agree, then its closed group's pose (docs/timesync.md, 'Provisional poses'); the "
        "store and REST keep closed groups' poses only",
    )
    capture_dir: Path | None = Field(default=None, description="write a capture of the port here")
    log_level: str = Field(
        default="INFO", description="logging level: " + ", ".join(LOG_LEVELS) + " (any case)"
    )

    @field_validator("scenario")
    @classmethod
    def _check_scenario(cls, v: str) -> str:
        if v not in SCENARIOS:
            raise ValueError(f"unknown scenario {v!r}; known: {', '.join(sorted(SCENARIOS))}")
        return v

    @field_validator("log_level")
    @classmethod
    def _check_log_level(cls, v: str) -> str:
        if v.upper() not in LOG_LEVELS:
            raise ValueError(f"unknown log level {v!r}; valid: {', '.join(LOG_LEVELS)}")
        return v.upper()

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
