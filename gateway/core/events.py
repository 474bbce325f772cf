"""Events the core returns to the shell, and the small value types they carry.

Everything here is a frozen, slotted dataclass: events are facts about what the pipeline
saw or decided, they are never mutated, and they are cheap to create on the hot path.
Times are gateway seconds (the gateway's epoch; in replay the capture's time base).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.messages import Block, NodeStatus, RangingReport, VisionReport
from protocol.xbee import AtCommand, TransmitRequest

__all__ = [
    "BeaconSent",
    "Event",
    "GroupClosed",
    "MeasurementReceived",
    "NodeJoined",
    "PayloadRejected",
    "PoseEstimated",
    "SendFrame",
    "StatusReceived",
    "View",
    "ViewGroup",
]


@dataclass(frozen=True, slots=True)
class View:
    """One node's view of one signature at one key-frame instant.

    `t_claimed` is the timestamp the node wrote (its synchronised time); `t_est` is the
    gateway's estimate of the true sampling instant and `sigma` its standard uncertainty.
    `blocks` are the key frame's blocks of this signature, largest first (PIXY order).
    """

    node_id: int
    signature: int
    index: int
    seq: int
    t_claimed: float
    t_est: float
    sigma: float
    interpolated: bool
    blocks: tuple[Block, ...]
    rx_time: float


@dataclass(frozen=True, slots=True)
class ViewGroup:
    """The views of one signature at one key-frame instant (paper: one "group").

    `t_u_ms` is the paper's t^u, the spread (max - min) of claimed timestamps;
    `spread_est_ms` the spread of the estimated true sampling instants. `t` is the mean of
    the views' `t_est`. A group that had to be reopened by a late key frame is emitted again
    with `late=True` and `revision` counting up from 0.
    """

    signature: int
    index: int
    instant: float
    t: float
    t_u_ms: float
    spread_est_ms: float
    views: tuple[View, ...]
    late: bool
    revision: int
    closed_at: float
    reason: str  # "complete", "schedule", "watermark", "late", "flush" or "provisional"

    @property
    def nodes(self) -> tuple[int, ...]:
        return tuple(v.node_id for v in self.views)


@dataclass(frozen=True, slots=True)
class GroupClosed:
    group: ViewGroup


Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class PoseEstimated:
    """A robot's 3D position fused from one closed group (gateway.core.fusion).

    `position` is the raw estimate (metres, world frame) at gateway time `t` (the group's
    instant), `covariance` its first-order covariance (m^2, pixel noise only), `views` the
    node ids of the views used, `tracked`/`velocity` the robot's Kalman track after this
    measurement, `accepted` whether the tracker's gate let it in, `closed_at` the gateway time
    its group closed (when the pose became available). `provisional`: fused from a group still
    open (clustering.py, "Provisional groups"); the closed group's pose of the same robot and
    index follows and replaces it, and the tracker never took it.
    """

    robot: int
    index: int
    t: float
    position: Vec3
    covariance: tuple[Vec3, Vec3, Vec3]
    views: tuple[int, ...]
    method: str
    reproj_rms_px: float
    tracked: Vec3
    velocity: Vec3
    accepted: bool
    late: bool
    revision: int
    closed_at: float
    provisional: bool = False

    def pose_record(self) -> dict[str, object]:
        """The JSON-lines record (`replay --out`, REST, WebSocket, MQTT, SQLite): the pose
        fields first, then what a motion-capture stream carries besides (docs/cameras.md).
        Vectors to 1e-6 m (m/s), the covariance to 1e-12 m^2 (`_matrix`)."""
        x, y, z = self.position
        tx, ty, tz = self.tracked
        vx, vy, vz = self.velocity
        return {
            "type": "pose",
            "robot": self.robot,
            "t": self.t,
            "index": self.index,
            "position": [round(x, 6), round(y, 6), round(z, 6)],
            "views": list(self.views),
            "method": self.method,
            "reproj_rms_px": round(self.reproj_rms_px, 4),
            "tracked": [round(tx, 6), round(ty, 6), round(tz, 6)],
            "velocity": [round(vx, 6), round(vy, 6), round(vz, 6)],
            "accepted": self.accepted,
            "latency_s": round(self.closed_at - self.t, 6),
            "revision": self.revision,
            "provisional": self.provisional,
            "covariance": _matrix(self.covariance),
        }


def _matrix(m: tuple[Vec3, Vec3, Vec3]) -> list[list[float]] | None:
    """A 3 x 3 covariance for JSON (m^2, to 1e-12 m^2), or None where it is not finite."""
    (a, b, c), (d, e, f), (g, h, i) = m
    total = a + b + c + d + e + f + g + h + i  # finite only if every element is
    if not math.isfinite(total) and not all(math.isfinite(v) for v in (a, b, c, d, e, f, g, h, i)):
        return None
    return [
        [round(a, 12), round(b, 12), round(c, 12)],
        [round(d, 12), round(e, 12), round(f, 12)],
        [round(g, 12), round(h, 12), round(i, 12)],
    ]


@dataclass(frozen=True, slots=True)
class SendFrame:
    """A frame the core wants written to the radio; report it back with `feed_sent`."""

    frame: TransmitRequest | AtCommand
    reason: str  # "beacon", "coordinator query"


@dataclass(frozen=True, slots=True)
class CoordinatorChecked:
    """Every query of a round was answered: the coordinator's settings and what is wrong."""

    time: float
    state: dict[str, object]
    warnings: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class BeaconSent:
    """A SyncBeacon left the gateway (seen through `feed_sent`)."""

    time: float
    node_id: int  # 255: broadcast
    beacon_seq: int
    gateway_time_ms: int
    latency_us: int


@dataclass(frozen=True, slots=True)
class NodeJoined:
    """The first message from a node id, or a node that rebooted (FIRST flag)."""

    time: float
    node_id: int
    src64: int
    src16: int
    rebooted: bool


@dataclass(frozen=True, slots=True)
class StatusReceived:
    time: float
    status: NodeStatus


@dataclass(frozen=True, slots=True)
class CameraChanged:
    """A node's NodeStatus names another camera than its previous one (SPEC 5.3): 0 none,
    1 CMUcam5, 2 Pixy2. new == 0 after a camera: the node lost it (unplugged or failing)."""

    time: float
    node_id: int
    old: int
    new: int


@dataclass(frozen=True, slots=True)
class MeasurementReceived:
    """Ranging or vision data for the node map (kept by the registry, used by calibration)."""

    time: float
    message: RangingReport | VisionReport


@dataclass(frozen=True, slots=True)
class PayloadRejected:
    """RF data that did not decode; the pipeline counts it and goes on."""

    time: float
    src64: int
    error: str


Event = (
    GroupClosed
    | PoseEstimated
    | SendFrame
    | CoordinatorChecked
    | BeaconSent
    | NodeJoined
    | StatusReceived
    | CameraChanged
    | MeasurementReceived
    | PayloadRejected
)
