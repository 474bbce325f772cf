"""The API's records: every REST response is one of these pydantic models, returned as it is.

Each model declares all its fields (none allows extra keys), so `/docs` and `/openapi.json`
document every field a client can receive, and a response that carried an undeclared key
would be a bug the service tests catch (tests/service/test_api_models.py compares the live
service's answers with these declarations). Counters the core keeps in its own dataclasses
(pipeline, fusion, frame decoder, serial link, process) are embedded as those dataclasses, so a
counter added there is documented here without a second list.

The service builds the records on its event loop (`GatewayService.health()`, `nodes()`): a
record is a snapshot, copied out of the live state, safe to serialise on any thread.

What is not here: the JSON-lines records of `replay --out/--groups` and the WebSocket
events; `Pose` is the same object as a pose event and `replay --out`'s lines.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from gateway.calibration.nodemap import DEFAULT_METHOD as DEFAULT_NODEMAP_METHOD
from gateway.calibration.nodemap import NodeMapMethod
from gateway.core.clustering import ClusterStats
from gateway.core.fusion import FusionStats
from gateway.core.pipeline import PipelineStats
from gateway.core.registry import NodeRecord, RegistryStats
from gateway.core.timesync import ClockState, TimesyncStats
from gateway.io.process import ProcessStats
from gateway.io.serial import SerialLinkStats
from protocol.xbee import DecoderStats

__all__ = [
    "CameraEntry",
    "CamerasDocument",
    "CoordinatorView",
    "ErrorDetail",
    "Group",
    "GroupView",
    "Health",
    "Measurements",
    "MqttView",
    "Node",
    "NodeMap",
    "NodeMapEntry",
    "NodeMapRequest",
    "NodeMapStatus",
    "NodeStatusView",
    "Pose",
    "PosePrediction",
    "ServiceCounters",
    "ValidationErrors",
    "ValidationIssue",
]


class Record(BaseModel):
    """Base of every API record: unknown keys are an error, never passed through."""

    model_config = ConfigDict(extra="forbid")


class Pose(Record):
    """One fused robot position (the same object `replay --out` writes)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "example": {
                "type": "pose",
                "robot": 1,
                "t": 12.5,
                "index": 25,
                "position": [1.8, 2.2, 0.3],
                "views": [1, 2, 4],
                "method": "robust",
                "reproj_rms_px": 0.8,
                "tracked": [1.79, 2.21, 0.3],
                "velocity": [0.21, -0.05, 0.0],
                "accepted": True,
                "latency_s": 2.32,
                "revision": 0,
                "covariance": [[4e-6, 1e-7, 0.0], [1e-7, 5e-6, 2e-7], [0.0, 2e-7, 9e-6]],
            }
        },
    )
    type: Literal["pose"] = "pose"
    robot: int = Field(description="robot id: the PIXY signature of its helmet")
    t: float = Field(description="gateway time of the key-frame instant (s)")
    index: int = Field(description="key-frame index: t / key-frame period")
    position: list[float] = Field(description="fused position, metres, world frame")
    views: list[int] = Field(description="nodes whose views were used")
    method: str = Field(description="fusion method that produced it")
    reproj_rms_px: float | None = Field(None, description="RMS reprojection error (px)")
    tracked: list[float] | None = Field(None, description="Kalman-tracked position, metres")
    velocity: list[float] | None = Field(None, description="Kalman-tracked velocity, m/s")
    accepted: bool | None = Field(
        None, description="the tracker took this estimate (false: an implausible jump)"
    )
    latency_s: float | None = Field(
        None, description="gateway time from the key-frame instant to the pose (s)"
    )
    revision: int | None = Field(
        None, description="0; higher when late views revised the pose of this index"
    )
    provisional: bool | None = Field(
        default=None,
        description="true: from a group still open (WebSocket and MQTT only; the closed "
        "group's pose of this robot and index follows); stored poses are never provisional",
    )
    covariance: list[list[float]] | None = Field(
        None,
        description="3 x 3 covariance of `position` (m^2), first-order in pixel noise "
        "(docs/cameras.md); null where it is not finite",
    )
    run: int | None = Field(
        None, description="the gateway run (one start) that produced it; null outside the store"
    )
    t_wall: float | None = Field(None, description="t as UTC seconds since 1970 (the store's)")


class PosePrediction(Record):
    """A robot's position now-cast: the tracker's state predicted from its newest accepted
    pose to the gateway's current time, not a measurement (docs/cameras.md, "Now-cast")."""

    type: Literal["prediction"] = "prediction"
    robot: int = Field(description="robot id: the PIXY signature of its helmet")
    predicted: Literal[True] = Field(
        default=True, description="always true: a prediction, not a pose"
    )
    t: float = Field(
        description="gateway time the state is predicted to (s): now, or t_measured when "
        "that is later (a key frame claimed ahead of the gateway's clock)"
    )
    position: list[float] = Field(description="predicted position, metres, world frame")
    velocity: list[float] = Field(description="tracked velocity, m/s")
    covariance: list[list[float]] = Field(
        description="3 x 3 covariance of `position` (m^2), grown by the motion model over age_s"
    )
    t_measured: float = Field(description="gateway time of the newest pose it is predicted from")
    age_s: float = Field(description="t - t_measured: how far ahead of a measurement it is (s)")
    run: int | None = Field(None, description="the gateway run (one start) it belongs to")


class GroupView(Record):
    """One node's view in a group."""

    node: int = Field(description="node id")
    t_claimed: float = Field(description="the key frame's time as the node stamped it (s)")
    t_est: float = Field(description="the gateway's estimate of the true sampling instant (s)")
    sigma: float = Field(description="standard uncertainty of t_est (s)")


class Group(Record):
    """A closed view group: the views of one robot at one key-frame instant (the same object
    `replay --groups` writes and the WebSocket sends)."""

    type: Literal["group"] = "group"
    robot: int = Field(description="robot id: the PIXY signature of its helmet")
    index: int = Field(description="key-frame index")
    t: float = Field(description="mean of the views' t_est (s)")
    t_u_ms: float = Field(description="the paper's t^u: spread of the claimed times (ms)")
    late: bool = Field(description="reopened by a late key frame and emitted again")
    revision: int = Field(description="0, counting up with each late reopening")
    spread_est_ms: float = Field(description="spread of the estimated sampling instants (ms)")
    views: list[GroupView]
    run: int | None = Field(
        None, description="the gateway run (one start) that produced it; null outside the store"
    )
    t_wall: float | None = Field(None, description="t as UTC seconds since 1970 (the store's)")


class NodeStatusView(Record):
    """The node's newest NodeStatus message (SPEC.md)."""

    firmware: str = Field(description="firmware version, major.minor")
    uptime_ms: int
    free_ram: int = Field(description="free RAM on the node (bytes)")
    pixy_type: int = Field(description="camera: 0 none, 1 CMUcam5, 2 Pixy2")
    tx_failures: int
    pixy_errors: int


class Node(Record):
    """A node as the gateway knows it: addresses, link counters, clock and status."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "example": {
                "node": 3,
                "address64": "0013A20040A1B2C3",
                "address16": "1003",
                "first_seen": 1.2,
                "last_seen": 120.4,
                "age_s": 0.3,
                "messages": 240,
                "reports": 118,
                "duplicates": 0,
                "reboots": 0,
                "beacons_sent": 24,
                "beacons_delivered": 24,
                "beacons_failed": 0,
                "synced": True,
                "offset_ms": 2.1,
                "rate_ppm": -1840.0,
                "jitter_ms": 0.4,
                "pairs": 8,
                "beacon_age_s": 1.1,
                "status": None,
            }
        },
    )
    node: int = Field(description="node id (1..254)")
    address64: str = Field(description="64-bit XBee address, hex")
    address16: str = Field(description="16-bit network address, hex")
    first_seen: float = Field(description="gateway time of its first message (s)")
    last_seen: float = Field(description="gateway time of its newest message (s)")
    age_s: float = Field(description="since its newest message (s)")
    messages: int
    reports: int
    duplicates: int
    reboots: int
    beacons_sent: int
    beacons_delivered: int
    beacons_failed: int
    synced: bool = Field(
        description="synchronised: the clock model's verdict, else the newest report's flag"
    )
    # the clock model (docs/timesync.md); null before the node's first beacon pair
    offset_ms: float | None = Field(description="gateway minus node time at the newest pair")
    rate_ppm: float | None = Field(description="how much faster gateway time runs")
    jitter_ms: float | None = Field(description="residual RMS of the clock fit")
    pairs: int | None = Field(description="(local, gateway) pairs in the clock fit")
    beacon_age_s: float | None = Field(description="since the newest beacon the node used")
    status: NodeStatusView | None = Field(description="newest NodeStatus; null before one")

    @classmethod
    def of(cls, rec: NodeRecord, clock: ClockState | None, now: float) -> Node:
        s = rec.status
        return cls(
            node=rec.node_id,
            address64=f"{rec.src64:016X}",
            address16=f"{rec.src16:04X}",
            first_seen=round(rec.first_seen, 3),
            last_seen=round(rec.last_seen, 3),
            age_s=round(now - rec.last_seen, 3),
            messages=rec.messages,
            reports=rec.reports,
            duplicates=rec.duplicates,
            reboots=rec.reboots,
            beacons_sent=rec.beacons_sent,
            beacons_delivered=rec.beacons_delivered,
            beacons_failed=rec.beacons_failed,
            synced=clock.synced if clock is not None else rec.last_report_synced,
            offset_ms=_round(clock.offset_ms) if clock else None,
            rate_ppm=_round(clock.rate_ppm) if clock else None,
            jitter_ms=_round(clock.jitter_ms) if clock else None,
            pairs=clock.pairs if clock else None,
            beacon_age_s=_round(clock.beacon_age_s) if clock else None,
            status=None
            if s is None
            else NodeStatusView(
                firmware=f"{s.fw_major}.{s.fw_minor}",
                uptime_ms=s.uptime_ms,
                free_ram=s.free_ram,
                pixy_type=s.pixy_type,
                tx_failures=s.tx_failures,
                pixy_errors=s.pixy_errors,
            ),
        )


class CoordinatorView(Record):
    """The coordinator's settings, as its AT answers gave them, and what is wrong."""

    status: str = Field(
        description='"answering"; "asked" (no answer yet); "not answering" (run logs why)'
    )
    answered: bool = Field(description="the coordinator answered the gateway's AT queries")
    address64: str | None
    api_mode: int | None = Field(description="AP")
    api_options: int | None = Field(description="AO")
    baud: int | None = Field(description="BD, as a baud rate")
    pan_id: str | None = Field(description="ID")
    channel: int | None = Field(description="CH")
    firmware: str | None = Field(description="VR")
    hardware: str | None = Field(description="HV")
    warnings: list[str] = Field(description="settings that do not fit the gateway's")


class MqttView(Record):
    """The MQTT bridge's link and counters (docs/mqtt.md)."""

    broker: str
    connected: bool
    connects: int
    disconnects: int
    connect_failures: int
    published: int
    dropped_oldest: int = Field(description="stream records dropped while the broker was slow")
    publish_errors: int
    bad_events: int
    bridge_errors: int
    queued: int
    state_pending: int
    inflight: int
    last_error: str | None


class ServiceCounters(Record):
    """What the service itself counted."""

    chunks: int = Field(description="serial chunks read")
    groups: int = Field(description="view groups closed")
    poses: int = Field(description="poses fused")
    payload_rejected: int = Field(description="RF payloads that did not decode")
    handler_errors: int = Field(description="events whose handling failed (logged)")
    events_dropped_slow_clients: int = Field(
        description="events not queued for a WebSocket client that did not keep up"
    )
    websocket_clients: int = Field(description="WebSocket clients subscribed now")


@dataclass(slots=True)
class RegistryCounters(RegistryStats):
    nodes: int = 0  # nodes the registry keeps


class StageCounters(Record):
    """Every counter of the data path by stage (gateway.core.pipeline.Pipeline.counters)."""

    pipeline: PipelineStats
    registry: RegistryCounters
    timesync: TimesyncStats
    clustering: ClusterStats
    fusion: FusionStats | None = Field(None, description="absent without cameras")


class StoreView(Record):
    """The SQLite store's writer (gateway/io/store.py): counters, queue, last error."""

    path: str
    run: int = Field(description="this run's id in the store")
    run_started_utc: str
    accepted: int
    written: int
    commits: int
    write_failures: int
    dropped_queue_full: int
    lost_at_close: int
    pruned_rows: int
    queued: int = Field(description="rows accepted and not yet committed")
    queue_max: int
    writing: bool = Field(description="false while writes fail (disk full, database locked)")
    failing_for_s: float | None
    last_error: str | None
    max_age_days: float | None = Field(description="retention by age; null: none")
    max_size_mb: float | None = Field(description="retention by size; null: none")


class CaptureView(Record):
    """The capture being written (gateway/io/capture.py)."""

    path: str
    records: int
    dropped: int = Field(description="records not written while paused")
    paused: str | None = Field(description="why writing is paused, e.g. disk full; null")


class MeasuredCounts(Record):
    """How many measurements of the node map (docs/nodemap.md, MEAS.json)."""

    nodes: int = Field(description="nodes that sent ranging or vision reports")
    ranged_nodes: int = Field(description="nodes with at least one range")
    ranged_pairs: int = Field(description="node pairs with a range")
    sightings: int = Field(description="vision sightings (other nodes' markers seen)")


class NodeMapStatus(Record):
    """The live node map (docs/nodemap.md, "The live node map"): what the gateway holds, and
    when, by which method and from what the served map was computed."""

    received: MeasuredCounts = Field(description="the measurements the gateway holds now")
    auto: bool = Field(description="the map is recomputed by itself (setting nodemap.auto)")
    rule: str = Field(description="when the gateway recomputes the map by itself")
    computing: bool = Field(description="a computation is running (off the event loop)")
    computations: int = Field(description="computations finished this run (auto and requested)")
    failures: int = Field(description="computations this run that gave no map")
    trigger: Literal["auto", "request", "stored"] | None = Field(
        description="what computed the served map: the rule, a POST, or an earlier run (the "
        "store); null: no map"
    )
    method: str | None = Field(description="node-map method of the served map; null: no map")
    computed_at_s: float | None = Field(
        description="gateway time (s) when the served map was computed; null: not this run"
    )
    computed_utc: str | None = Field(description="the same as UTC (ISO 8601); null: not this run")
    duration_s: float | None = Field(description="how long that computation took (wall s)")
    computed_from: MeasuredCounts | None = Field(
        description="the measurements it was computed from; null: not this run"
    )
    last_error: str | None = Field(
        description="why the newest computation gave no map; null when it gave one"
    )


class Health(Record):
    """Liveness, the serial link, and the counters of every stage."""

    status: Literal["ok", "degraded"] = Field(
        description="degraded: the serial port is closed, or open with no frame for more than "
        "3 sync periods (gateway/io/liveness.py); `reason` says which"
    )
    reason: str | None = Field(default=None, description='why "degraded"; null when "ok"')
    version: str
    uptime_s: float
    process: ProcessStats
    mqtt: MqttView | None = Field(description="null when the bridge is off")
    coordinator: CoordinatorView
    serial: SerialLinkStats
    decoder: DecoderStats
    pipeline: PipelineStats
    fusion: FusionStats | None = Field(description="null without cameras (no fusion)")
    method: str | None = Field(description="fusion method; null without cameras")
    service: ServiceCounters
    counters: StageCounters
    store: StoreView
    capture: CaptureView | None = Field(description="null when not recording")
    sync_mode: Literal["coarse", "fine"]
    nodemap: NodeMapStatus | None = Field(
        default=None,
        description="the live node map; null only from a runtime without a live gateway",
    )


class NodeMapEntry(Record):
    id: int = Field(description="node id")
    position: list[float] | None = Field(description="[x, y] metres; null: not placed")
    heading: float | None = Field(description="radians; null: unknown")
    good: bool
    residual_m: float | None = Field(description="RMS disagreement with its ranges (m)")


class NodeMap(Record):
    """NODEMAP.json (docs/nodemap.md): where every node stands and which way it faces."""

    frame: Literal["relative", "world"]
    method: str
    unit_m: float
    nodes: list[NodeMapEntry]


class VisionSeen(Record):
    """What one node's camera saw of the other nodes' markers (SPEC.md 5.5)."""

    node: int
    seen: list[list[float]] = Field(description="[range_m, bearing_rad] per marker seen")


class Measurements(Record):
    """MEAS.json (docs/nodemap.md) of what the gateway received: the newest ranging and
    vision rounds per node. Save it and give it to `calibrate nodes` with the ranges a tape
    measure gave (XBee S2 radios cannot range). Compass headings, which the camera nodes'
    firmware does not send, are left out."""

    nodes: list[int]
    ranges: list[list[float]] = Field(description="[node, neighbour, metres]")
    vision: list[VisionSeen]


class NodeMapRequest(BaseModel):
    method: NodeMapMethod = Field(DEFAULT_NODEMAP_METHOD, description="node-map method")


Matrix = list[list[float]]


class CameraEntry(Record):
    """One camera of CAMERAS.json (docs/cameras.md); camera id = node id. A hand-written
    file may give only K, R and t, or only P: what it leaves out is null."""

    id: int
    image_size: list[int] | None = None
    P: Matrix | None = None
    K: Matrix | None = None
    kc: list[float] | None = None
    R: Matrix | None = None
    t: list[float] | None = None
    Kn: Matrix | None = None
    center: list[float] | None = None
    viewing_direction: list[float] | None = None
    rms_px: float | None = None
    world_error_mm: float | None = None
    n_points: int | None = None
    boards: list[str] | None = None
    method: str | None = None
    warnings: list[str] | None = None


class CamerasDocument(Record):
    """CAMERAS.json as loaded by the gateway."""

    format: str = "wmsn-cameras"
    version: int = 1
    cameras: list[CameraEntry]


def _round(value: float | None) -> float | None:
    """3 decimals; None for None and for NaN (no fit yet)."""
    if value is None or value != value:
        return None
    return round(value, 3)


class ErrorDetail(Record):
    """Every error answer but a failed parameter check (400, 401, 403, 404, 409, 413)."""

    detail: str = Field(description="one sentence: what was wrong and where")


class ValidationIssue(Record):
    loc: list[str | int] = Field(description='where: ["path" | "query" | "body", name, ...]')
    msg: str = Field(description="what is wrong with it")
    type: str = Field(description="pydantic's error type, e.g. less_than_equal")


class ValidationErrors(Record):
    """A 422: each parameter or body field that failed its check, or one sentence for a check
    across parameters (`until` before `since`)."""

    detail: list[ValidationIssue] | str
