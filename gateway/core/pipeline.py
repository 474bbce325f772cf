"""The gateway's one data path, as a pure state machine (ARCHITECTURE.md "the one path").

    Pipeline.feed_received(rx_time, frame)  frames read from the radio
    Pipeline.feed_sent(tx_time, frame)      frames written to the radio (the shell reports
                                            them once written; in replay: the capture's tx)
    Pipeline.tick(now)                      timers: watermarks and, live, beacons due
    Pipeline.finish()                       end of input: close what is still open

Each returns a list of events (gateway.core.events). Times are gateway seconds; gateway
time in ms is `time * 1000`. The pipeline never reads a clock, never sleeps, never does
I/O and never raises on what the radio delivers: bad payloads become `PayloadRejected`
events and counters. Live and replay run the same code; in replay `generate_beacons` is off
and the beacons come from the capture through `feed_sent`.

ReceivePacket / ExplicitRxIndicator -> protocol.messages.decode ->
  DetectionReport: registry -> duplicate filter -> timesync (pairs, estimates) -> clustering
  NodeStatus: registry, and CameraChanged when its camera type differs from the last;
  RangingReport / VisionReport: kept per node (node map)
TransmitStatus -> timesync (the timing point of a beacon) and link counters.

With cameras (`PipelineConfig.cameras`, node id -> CameraModel), every GroupClosed is
followed by a PoseEstimated event when the group can be fused (gateway.core.fusion), with
`PipelineConfig.method` (default ``robust``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from gateway.core.clustering import ClusterConfig, Clusterer
from gateway.core.coordinator import QUERIED, CoordinatorInfo
from gateway.core.events import (
    BeaconSent,
    CameraChanged,
    CoordinatorChecked,
    Event,
    GroupClosed,
    MeasurementReceived,
    NodeJoined,
    PayloadRejected,
    SendFrame,
    StatusReceived,
    View,
    ViewGroup,
)
from gateway.core.fusion import Fusion
from gateway.core.registry import Registry
from gateway.core.timesync import SyncMode, TimeSync, TimesyncConfig, unwrap_u32
from gateway.geometry.camera import CameraModel
from gateway.geometry.triangulation import Method
from protocol import layout as L
from protocol.messages import (
    DecodeError,
    DetectionReport,
    NodeStatus,
    RangingReport,
    SyncBeacon,
    UnknownMessage,
    VisionReport,
    decode,
)
from protocol.xbee import (
    AtCommandResponse,
    ExplicitRxIndicator,
    Frame,
    ModemStatus,
    ReceivePacket,
    TransmitRequest,
    TransmitStatus,
    encode_frame,
)

__all__ = ["Pipeline", "PipelineConfig", "PipelineStats"]


@dataclass(frozen=True, slots=True)
class PipelineConfig:
    timesync: TimesyncConfig = field(default_factory=TimesyncConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    generate_beacons: bool = True  # live: the core schedules beacons; replay: off
    active_within_s: float = 3.0  # a node is expected in groups if it reported this recently
    cameras: Mapping[int, CameraModel] | None = None  # node id -> camera; None: no fusion
    method: Method = "robust"
    motion_compensation: bool | None = None  # None: on for robust, off for the paper's methods
    edge_correction: bool | None = None  # border-cut boxes (fusion.py); None: as motion

    @classmethod
    def for_mode(
        cls,
        sync: SyncMode,
        *,
        generate_beacons: bool = True,
        cameras: Mapping[int, CameraModel] | None = None,
        method: Method = "robust",
    ) -> PipelineConfig:
        return cls(
            timesync=TimesyncConfig(mode=sync),
            generate_beacons=generate_beacons,
            cameras=cameras,
            method=method,
        )


@dataclass(slots=True)
class PipelineStats:
    frames_received: int = 0
    frames_sent: int = 0
    reports: int = 0
    unsynced_reports: int = 0
    payload_errors: int = 0
    unknown_messages: int = 0
    ignored_frames: int = 0


class Pipeline:
    __slots__ = (
        "_first_report",
        "_round_answers",
        "clusterer",
        "config",
        "coordinator",
        "fusion",
        "registry",
        "stats",
        "timesync",
    )

    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = config or PipelineConfig()
        self.timesync = TimeSync(self.config.timesync)
        self.clusterer = Clusterer(self.config.cluster)
        self.registry = Registry()
        self.coordinator = CoordinatorInfo(self.config.timesync.api_mode, self.config.timesync.baud)
        self._round_answers = 0
        self.stats = PipelineStats()
        self._first_report: float | None = None
        c = self.config
        self.fusion: Fusion | None = (
            Fusion(
                c.cameras,
                c.method,
                motion_compensation=c.motion_compensation,
                edge_correction=c.edge_correction,
            )
            if c.cameras
            else None
        )

    def _closed(self, groups: Iterable[ViewGroup]) -> list[Event]:
        """GroupClosed for each group, each followed by its PoseEstimated when fused."""
        out: list[Event] = []
        for g in groups:
            out.append(GroupClosed(g))
            if self.fusion is not None:
                pose = self.fusion.on_group(g)
                if pose is not None:
                    out.append(pose)
        return out

    def _expected(self, now: float) -> frozenset[int]:
        """Nodes a group waits for; none (watermark only) until the node set has settled."""
        window = self.config.active_within_s
        if self._first_report is None or now - self._first_report < window:
            return frozenset()
        return self.registry.active(now, window)

    # --- input -----------------------------------------------------------------------------
    def feed_received(self, rx_time: float, frame: Frame) -> list[Event]:
        self.stats.frames_received += 1
        if isinstance(frame, ReceivePacket | ExplicitRxIndicator):
            return self._rf_data(rx_time, frame.src64, frame.src16, frame.data)
        if isinstance(frame, TransmitStatus):
            rec = self.timesync.on_transmit_status(rx_time, frame)
            if rec is not None:
                node = self.registry.nodes.get(rec.node_id)
                if node is not None:
                    node.beacon_retries += frame.retries
                    if rec.delivered:
                        node.beacons_delivered += 1
                    else:
                        node.beacons_failed += 1
            return []
        if isinstance(frame, ModemStatus):
            self.registry.stats.modem_status += 1
            return []
        if isinstance(frame, AtCommandResponse) and self.coordinator.on_response(frame):
            self._round_answers += 1
            if self._round_answers == len(QUERIED):
                info = self.coordinator
                return [CoordinatorChecked(rx_time, info.state(), tuple(info.warnings))]
            return []
        self.stats.ignored_frames += 1
        return []

    def start(self, now: float) -> list[Event]:
        """The port is open (at start, or back after a loss): ask the coordinator who it is."""
        self._round_answers = 0
        return [SendFrame(q, "coordinator query") for q in self.coordinator.queries(now)]

    def feed_sent(self, tx_time: float, frame: Frame) -> list[Event]:
        self.stats.frames_sent += 1
        if not isinstance(frame, TransmitRequest):
            return []
        try:
            msg = decode(frame.data)
        except DecodeError:
            msg = None
        if not isinstance(msg, SyncBeacon):
            self.timesync.note_write(
                tx_time, len(encode_frame(frame, self.config.timesync.api_mode))
            )
            return []
        rec = self.timesync.on_beacon_sent(tx_time, frame, msg)
        node = self.registry.nodes.get(msg.node_id)
        if node is not None:
            node.beacons_sent += 1
        return [
            BeaconSent(tx_time, msg.node_id, msg.beacon_seq, msg.gateway_time_ms, rec.latency_us)
        ]

    def tick(self, now: float) -> list[Event]:
        self.clusterer.set_expected(self._expected(now))
        out = self._closed(self.clusterer.advance(int(now * 1000.0)))
        if self.config.generate_beacons:
            for tx in self.timesync.due_beacons(now, self.registry.addresses()):
                out.append(SendFrame(tx, "beacon"))
        return out

    def finish(self) -> list[Event]:
        return self._closed(self.clusterer.flush())

    def sizes(self) -> dict[str, int]:
        sizes = {f"cluster.{k}": v for k, v in self.clusterer.sizes().items()}
        sizes.update({f"timesync.{k}": v for k, v in self.timesync.sizes().items()})
        sizes["registry.nodes"] = len(self.registry.nodes)
        if self.fusion is not None:
            sizes.update({f"fusion.{k}": v for k, v in self.fusion.sizes().items()})
        return sizes

    # --- messages ----------------------------------------------------------------------------
    def _rf_data(self, t: float, src64: int, src16: int, data: bytes) -> list[Event]:
        try:
            msg = decode(data)
        except DecodeError as exc:
            self.stats.payload_errors += 1
            self.registry.stats.payload_errors += 1
            return [PayloadRejected(t, src64, str(exc))]
        if isinstance(msg, UnknownMessage):
            self.stats.unknown_messages += 1
            return []
        if isinstance(msg, SyncBeacon):
            self.stats.ignored_frames += 1
            return []
        out: list[Event] = []
        crc = int.from_bytes(data[-2:], "big")
        is_new = self.registry.note(msg.node_id, src64, src16, t)
        rebooted = not is_new and self._restarted(msg, crc)
        if is_new or rebooted:
            node = self.registry.nodes[msg.node_id]
            node.reports_at_start = node.reports
            if rebooted:
                node.reboots += 1
            out.append(NodeJoined(t, msg.node_id, src64, src16, rebooted))
            # A (re)started node gets a beacon at once, whatever the round schedule, so it
            # reports synchronised key frames from its first report period on.
            if self.config.generate_beacons:
                tx = self.timesync.beacon_now(t, msg.node_id, src64, src16)
                out.append(SendFrame(tx, "beacon"))
        if isinstance(msg, DetectionReport):
            out.extend(self._report(t, msg, crc))
        elif isinstance(msg, NodeStatus):
            rec = self.registry.nodes[msg.node_id]
            before = rec.status.pixy_type if rec.status is not None else None
            rec.statuses += 1
            rec.status = msg
            out.append(StatusReceived(t, msg))
            # A boot status (seq 0) says nothing about the camera before the restart.
            if before is not None and msg.seq != 0 and before != msg.pixy_type:
                out.append(CameraChanged(t, msg.node_id, before, msg.pixy_type))
        elif isinstance(msg, RangingReport | VisionReport):
            self.registry.keep_measurement(msg)
            out.append(MeasurementReceived(t, msg))
        return out

    def _restarted(
        self, msg: DetectionReport | NodeStatus | RangingReport | VisionReport, crc: int
    ) -> bool:
        """Did a known node restart? Its boot NodeStatus (seq 0, not a copy of the last one),
        or a first report (FIRST, seq 0, not a duplicate) after reports since its last start;
        the boot status and the first report of one start count once."""
        node = self.registry.nodes[msg.node_id]
        if isinstance(msg, NodeStatus):
            return msg.seq == 0 and node.status is not None and msg != node.status
        if isinstance(msg, DetectionReport) and msg.flags & L.DR_FLAG_FIRST and msg.seq == 0:
            fresh = not self.clusterer.seen(msg.node_id, msg.seq, crc)
            return fresh and node.reports > node.reports_at_start
        return False

    def _report(self, t: float, r: DetectionReport, crc: int) -> list[Event]:
        node = self.registry.nodes[r.node_id]
        if self.clusterer.is_duplicate(r.node_id, r.seq, crc):
            node.duplicates += 1
            return []
        self.stats.reports += 1
        node.reports += 1
        if self._first_report is None:
            self._first_report = t
        synced = bool(r.flags & L.DR_FLAG_SYNCED)
        node.last_report_synced = synced
        node.last_report_time = t
        self.timesync.observe_report(r, t)
        if not synced:
            self.stats.unsynced_reports += 1
            return []
        now_ms = int(t * 1000.0)
        period = self.config.cluster.keyframe_period_ms
        views: list[View] = []
        covered: set[int] = set()
        for k, kf in enumerate(r.key_frames):
            if not r.flags & (L.DR_FLAG_KF0_VALID << k):
                continue
            claimed = unwrap_u32(kf.time_ms, now_ms)
            index = claimed // period
            pair = (index // L.KEYFRAMES_PER_REPORT) * L.KEYFRAMES_PER_REPORT
            covered.update(range(pair, pair + L.KEYFRAMES_PER_REPORT))
            interp = bool(r.flags & (L.DR_FLAG_KF0_INTERP << k))
            est = self.timesync.estimate(r.node_id, kf.time_ms, now_ms, interpolated=interp)
            by_sig: dict[int, list[int]] = {}
            for i, b in enumerate(kf.blocks):
                by_sig.setdefault(b.signature, []).append(i)
            for sig, idx in by_sig.items():
                views.append(
                    View(
                        node_id=r.node_id,
                        signature=sig,
                        index=index,
                        seq=r.seq,
                        t_claimed=claimed / 1000.0,
                        t_est=round(est.t_est_ms / 1000.0, 6),
                        sigma=round(est.sigma_ms / 1000.0, 6),
                        interpolated=interp,
                        blocks=tuple(kf.blocks[i] for i in idx),
                        rx_time=t,
                    )
                )
        if self.fusion is not None:
            self.fusion.observe(views)
        self.clusterer.set_expected(self._expected(t))
        groups = self.clusterer.add(r.node_id, views, sorted(covered), now_ms)
        return self._closed(groups)


def group_record(g: ViewGroup) -> dict[str, object]:
    """The JSON-lines record of a closed group (`replay --groups`), times in gateway seconds."""
    return {
        "type": "group",
        "robot": g.signature,
        "index": g.index,
        "t": g.t,
        "t_u_ms": g.t_u_ms,
        "late": g.late,
        "revision": g.revision,
        "spread_est_ms": g.spread_est_ms,
        "views": [
            {"node": v.node_id, "t_claimed": v.t_claimed, "t_est": v.t_est, "sigma": v.sigma}
            for v in g.views
        ],
    }
