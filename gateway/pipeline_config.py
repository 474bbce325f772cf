"""The one place where a run's options become the core's `PipelineConfig`.

`run` and `demo` build it from their `Settings`, `replay` from the capture's metadata (what
the gateway or the emulator that recorded it wrote: baud, API mode, sync mode, beacon
period and broadcast choice), each overridden by what the command line says. Both go
through `pipeline_config()`, so a replayed capture runs the pipeline the live gateway ran:
the UART times in the latency model come from the recorded baud, the decoder from the
recorded API mode, timesync from the recorded sync mode.

What it does not do: read files. Cameras are loaded by the caller (gateway.calibration.
camera_files) and handed in; metadata is the capture's already-parsed `meta` dict.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, cast, get_args

from gateway.config import Settings
from gateway.core.clustering import ClusterConfig
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.core.timesync import SyncMode, TimesyncConfig
from gateway.geometry.camera import CameraModel
from gateway.geometry.triangulation import Method
from gateway.io.capture import Capture
from gateway.io.replay import CaptureFeeder

__all__ = ["CaptureRun", "for_capture", "from_settings", "pipeline_config", "replay_feeder"]

_DEFAULTS = Settings.model_construct()  # the defaults of every setting, no file or env read
SYNC_MODES: tuple[str, ...] = get_args(SyncMode)


def pipeline_config(
    *,
    sync: SyncMode,
    baud: int,
    api_mode: int,
    sync_period_s: float,
    broadcast: bool,
    usb_latency_timer_ms: float,
    cameras: Mapping[int, CameraModel] | None,
    method: Method,
    generate_beacons: bool,
    provisional: bool = False,
) -> PipelineConfig:
    """The pipeline's configuration; every caller states every option (`provisional`: the
    live service's provisional poses, off in replay, whose outputs hold closed groups only)."""
    return PipelineConfig(
        timesync=TimesyncConfig(
            mode=sync,
            sync_period_ms=round(sync_period_s * 1000),
            broadcast=broadcast,
            baud=baud,
            api_mode=api_mode,
            usb_latency_timer_ms=usb_latency_timer_ms,
        ),
        generate_beacons=generate_beacons,
        cameras=cameras,
        method=method,
        cluster=ClusterConfig(provisional=provisional),
    )


def from_settings(
    settings: Settings, cameras: Mapping[int, CameraModel] | None = None
) -> PipelineConfig:
    """The live gateway's pipeline: it schedules the beacons itself."""
    return pipeline_config(
        sync=settings.sync.mode,
        baud=settings.serial.baud,
        api_mode=settings.serial.api_mode,
        sync_period_s=settings.sync.period_s,
        broadcast=settings.sync.use_broadcast,
        usb_latency_timer_ms=settings.serial.latency_timer_ms,
        cameras=cameras,
        method=settings.method,
        generate_beacons=True,
        provisional=settings.provisional_poses,
    )


@dataclass(frozen=True, slots=True)
class CaptureRun:
    """How a capture is replayed: the pipeline's configuration and the API mode of its bytes,
    with the sync mode the capture's nodes ran (None when its metadata does not say)."""

    config: PipelineConfig
    api_mode: int
    recorded_sync: SyncMode | None


def for_capture(
    meta: Mapping[str, Any],
    *,
    sync: SyncMode | None = None,
    api_mode: int | None = None,
    cameras: Mapping[int, CameraModel] | None = None,
    method: Method | None = None,
) -> CaptureRun:
    """The replay pipeline of a capture with metadata `meta`; the keyword options (the
    command line) win over the metadata, which wins over the settings' defaults. Beacons
    come from the capture's tx records, so none are generated."""
    recorded = meta.get("sync")
    recorded_sync = cast(SyncMode, recorded) if recorded in SYNC_MODES else None
    mode: SyncMode = sync or recorded_sync or _DEFAULTS.sync.mode
    broadcast = meta.get("broadcast")
    mode_default = _DEFAULTS.sync.model_copy(update={"mode": mode, "broadcast": None})
    api = api_mode or _int(meta.get("api_mode"), _DEFAULTS.serial.api_mode)
    config = pipeline_config(
        sync=mode,
        baud=_int(meta.get("baud"), _DEFAULTS.serial.baud),
        api_mode=api,
        sync_period_s=_float(meta.get("sync_period_s"), _DEFAULTS.sync.period_s),
        broadcast=broadcast if isinstance(broadcast, bool) else mode_default.use_broadcast,
        usb_latency_timer_ms=_float(
            meta.get("latency_timer_ms"), _DEFAULTS.serial.latency_timer_ms
        ),
        cameras=cameras,
        method=method or _DEFAULTS.method,
        generate_beacons=False,
    )
    return CaptureRun(config, api, recorded_sync)


def replay_feeder(
    capture: Capture,
    api_mode: int | None,
    sync: SyncMode | None,
    cameras: Mapping[int, CameraModel] | None,
    method: Method | None,
) -> CaptureFeeder:
    """The pipeline (no beacons) and feeder `replay` and `report` run a capture through,
    configured by `for_capture` from its metadata; the arguments given (not None) win."""
    setup = for_capture(capture.meta, sync=sync, api_mode=api_mode, cameras=cameras, method=method)
    ticks = any(r.direction == "tick" for r in capture.records)
    return CaptureFeeder(Pipeline(setup.config), setup.api_mode, recorded_ticks=ticks)


def _int(value: object, default: int) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) else default


def _float(value: object, default: float) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    return float(cast(float, value)) if ok else default
