"""The gateway's one data path, as a pure state machine (docs/architecture.md, "the one path").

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

import functools
import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field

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
    Block,
    DecodeError,
    DetectionReport,
    KeyFrame,
    NodeStatus,
    RangingReport,
    SyncBeacon,
    UnknownMessage,
    VisionReport,
    decode,
    unchecked,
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

# View(...) without the frozen dataclass's __init__ (one per key frame and signature): the
# same object (View has no __post_init__; tests/core/test_pipeline_fast_objects.py)
_NEW_VIEW = unchecked(View)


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
    # A node silent this long is forgotten (registry, clock model, beacons): node ids that
    # corrupted frames invent, or nodes taken away, do not stay for good. At most 254 nodes
    # (node ids 1..254) are ever known at once.
    node_expiry_s: float = 600.0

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
    frame_errors: int = 0  # any other failure while handling one frame (contained, counted)
    reports_before_first_beacon: int = 0  # SYNCED, but stamped under beacon_seq 0 (local time)
    reports_bad_timing: int = 0  # a key frame outside [K, K + SAMPLE_TOLERANCE_MS) of its instant
    blocks_bad_signature: int = 0  # blocks whose signature no PIXY sends (phantoms)
    nodes_expired: int = 0  # nodes silent for node_expiry_s, forgotten


@functools.lru_cache(maxsize=1 << 16)  # every u16 signature at most: asked once per block
def valid_signature(sig: int) -> bool:
    """A signature a PIXY can send: 1..7, or a colour code of 2..5 octal digits 1..7 with no
    digit repeated next to itself (two adjacent blobs of one colour are one blob). 0, 0x7FFF
    (octal 77777) and 0xFFFF, which corrupted or invented reports carry, are not."""
    if 1 <= sig <= 7:
        return True
    digits = f"{sig:o}"
    return (
        2 <= len(digits) <= 5
        and "0" not in digits
        and all(a != b for a, b in itertools.pairwise(digits))
    )


class Pipeline:
    __slots__ = (
        "_active",
        "_first_report",
        "_next_expiry",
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
        self._next_expiry = 0.0
        # (time, registry.active at that time, the oldest last report among those nodes), or
        # None when a report or a forgotten node may have changed it (see _expected)
        self._active: tuple[float, frozenset[int], float] | None = None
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
        """GroupClosed for each group, each followed by its PoseEstimated when fused; a
        provisional group gives only its (provisional) poses."""
        out: list[Event] = []
        for g in groups:
            if g.reason == "provisional":  # an open group (ClusterConfig.provisional): poses only
                if self.fusion is not None:
                    out.extend(self.fusion.provisional_poses(g))
                continue
            out.append(GroupClosed(g))
            if self.fusion is not None:
                out.extend(self.fusion.on_group_poses(g))
        return out

    def _expected(self, now: float) -> frozenset[int]:
        """Nodes a group waits for; none (watermark only) until the node set has settled."""
        window = self.config.active_within_s
        if self._first_report is None or now - self._first_report < window:
            return frozenset()
        # registry.active, kept from the last call while no report came and time went on
        # without its oldest node falling out of the window (a node out of it stays out
        # until it reports again); that is once per report and per node that falls silent,
        # not once per timer tick.
        cached = self._active
        if cached is not None and now >= cached[0] and now - cached[2] <= window:
            return cached[1]
        active = self.registry.active(now, window)
        times = [self.registry.nodes[n].last_report_time for n in active]
        oldest = min((x for x in times if x is not None), default=-math.inf)
        self._active = (now, active, oldest)
        return active

    def _active_after_report(
        self, node_id: int, t: float, synced: bool
    ) -> tuple[float, frozenset[int], float] | None:
        """The kept active set after `node_id` reported at `t`: it joins the set (SYNCED) or
        leaves it. The kept oldest report time stays a lower bound of the set's (the report
        is the newest), so `_expected`'s check still drops the set no later than a node
        falls out of the window, perhaps earlier (then it is computed afresh)."""
        cached = self._active
        if cached is None or t < cached[0]:
            return None
        active = cached[1]
        if synced != (node_id in active):
            active = active | {node_id} if synced else active - {node_id}
        return (t, active, cached[2])

    # --- input -----------------------------------------------------------------------------
    def feed_received(self, rx_time: float, frame: Frame) -> list[Event]:
        """Events from one received frame. Whatever goes wrong with this frame (a payload that
        does not decode, or any exception further on) ends as one PayloadRejected and a
        counter: the next frame, of the same serial chunk or not, is handled as usual."""
        self.stats.frames_received += 1
        try:
            return self._received(rx_time, frame)
        except Exception as exc:  # one frame must never stop the data path
            self.stats.frame_errors += 1
            what = f"{type(exc).__name__} while handling a {type(frame).__name__}: {exc}"
            return [PayloadRejected(rx_time, int(getattr(frame, "src64", 0)), what)]

    def _received(self, rx_time: float, frame: Frame) -> list[Event]:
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
        if now >= self._next_expiry:
            self._expire(now)
            self._next_expiry = now + 1.0
        self.clusterer.set_expected(self._expected(now))
        groups = self.clusterer.advance(int(now * 1000.0))
        out = self._closed(groups) if groups else []  # most ticks close nothing
        if self.config.generate_beacons:
            for tx in self.timesync.due_beacons(now, self.registry.addresses()):
                out.append(SendFrame(tx, "beacon"))
        return out

    def idle_until(self) -> float:
        """Gateway time (s) before which `tick`, with no input before it and at a time no
        earlier than the last input's, would only move the clustering watermark and the
        expiry schedule (`pass_time`): no node can be silent long enough to expire, no
        group is due or changed
        (`Clusterer.idle_below_ms`), and whether any node is expected stays as the clusterer
        has it (the newest SYNCED report stays within `active_within_s`, or the node set has
        not settled). -inf when the next tick may do more (beacons are generated, say)."""
        config, clusterer = self.config, self.clusterer
        if config.generate_beacons:
            return -math.inf
        until = (clusterer.idle_below_ms() - 1) / 1000.0
        # a look for silent nodes finds none (`pass_time` keeps the looks' schedule)
        quiet = self.registry.seen_floor() + (config.node_expiry_s - 1e-3)
        if quiet < until:
            until = quiet
        # whether `_expected` names any node stays as the clusterer has it while the newest
        # SYNCED report is within the window, or the first report is not yet 1 ms inside it
        if clusterer.has_expected:
            since = self.registry.newest_synced()
            if since is None:
                return -math.inf
        else:
            since = self._first_report
        if since is not None and since + (config.active_within_s - 1e-3) < until:
            until = since + (config.active_within_s - 1e-3)
        return until

    @property
    def expiry_due(self) -> float:
        """Gateway time (s) of the next tick's look for silent nodes."""
        return self._next_expiry

    def pass_time(self, now: float) -> None:
        """`tick(now)` before `idle_until()`: what it changes, the clustering watermark and,
        at or after `expiry_due`, when the next look for silent nodes is (this one finds
        none)."""
        if now >= self._next_expiry:
            self._next_expiry = now + 1.0
        self.clusterer.pass_time(int(now * 1000.0))

    def next_timer(self) -> float | None:
        """Gateway time (s) at which `tick` would next close a group if nothing arrived before
        (Clusterer.next_close_ms, half a millisecond after it so the watermark in whole ms has
        passed it); None when no group is open. The shell ticks then besides its period."""
        due = self.clusterer.next_close_ms()
        return None if due is None else (due + 0.5) / 1000.0

    def _timing_holds(self, claims: list[tuple[int, KeyFrame, int]]) -> bool:
        """SPEC.md 5.3: report period j holds key frame k at K = j * report_period_ms +
        k * keyframe_period_ms, claimed in [K, K + SAMPLE_TOLERANCE_MS); both of one j.
        `claims`: the sampled key frames as (k, key frame, claimed instant unwrapped, ms)."""
        report_ms = self.config.timesync.report_period_ms
        period = self.config.cluster.keyframe_period_ms
        first = None
        for k, _, claimed in claims:
            j, offset = divmod(claimed - k * period, report_ms)
            if offset >= L.SAMPLE_TOLERANCE_MS:
                return False
            if first is None:
                first = j
            elif j != first:
                return False
        return True

    def _expire(self, now: float) -> None:
        for node_id in self.registry.silent(now, self.config.node_expiry_s):
            self.registry.forget(node_id)
            self._active = None
            self.timesync.forget(node_id)
            self.stats.nodes_expired += 1

    def counters(self) -> dict[str, dict[str, int]]:
        """Every counter of the data path, one snapshot for the health view and /metrics:
        pipeline (frames, reports rejected and why), registry, timesync (unknown beacons,
        stale mappings, ...), clustering (late, too late, out of window, duplicates) and
        fusion. Plain ints, grouped by stage; names are stable."""
        out = {
            "pipeline": asdict(self.stats),
            "registry": {**asdict(self.registry.stats), "nodes": len(self.registry.nodes)},
            "timesync": asdict(self.timesync.stats),
            "clustering": asdict(self.clusterer.stats),
        }
        if self.fusion is not None:
            out["fusion"] = asdict(self.fusion.stats)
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
        node_id, seq, flags = r.node_id, r.seq, r.flags
        node = self.registry.nodes[node_id]
        if self.clusterer.is_duplicate(node_id, seq, crc):
            node.duplicates += 1
            return []
        stats = self.stats
        stats.reports += 1
        node.reports += 1
        if self._first_report is None:
            self._first_report = t
        synced = bool(flags & L.DR_FLAG_SYNCED)
        now_ms = int(t * 1000.0)
        # the sampled key frames: (k, key frame, claimed instant unwrapped near now, ms)
        claims = [
            (k, kf, unwrap_u32(kf.time_ms, now_ms))
            for k, kf in enumerate(r.key_frames)
            if flags & (L.DR_FLAG_KF0_VALID << k)
        ]
        if synced and not self._timing_holds(claims):
            stats.reports_bad_timing += 1
            return []  # neither a view nor a timing point for the clock model
        self.registry.note_report(node_id, t, synced)
        self._active = self._active_after_report(node_id, t, synced)
        self.timesync.observe_report(r, t)
        if not synced:
            stats.unsynced_reports += 1
            return []
        if r.beacon_seq == 0:
            # The node set SYNCED when it sent, but these key frames were stamped before it
            # had any beacon: in its local time, not gateway time (SPEC.md 5.3).
            stats.reports_before_first_beacon += 1
            return []
        views: list[View] = []
        pairs: set[int] = set()  # the first index of each report period the report covers
        period = self.config.cluster.keyframe_period_ms
        estimate = self.timesync.estimate
        for k, kf, claimed in claims:
            index = claimed // period
            pairs.add((index // L.KEYFRAMES_PER_REPORT) * L.KEYFRAMES_PER_REPORT)
            interp = bool(flags & (L.DR_FLAG_KF0_INTERP << k))
            est = estimate(node_id, kf.time_ms, now_ms, interpolated=interp)
            blocks: tuple[Block, ...] = kf.blocks
            by_sig: list[tuple[int, tuple[Block, ...]]]
            if len(blocks) == 1 and valid_signature(blocks[0].signature):
                by_sig = [(blocks[0].signature, blocks)]  # the usual key frame (_by_signature)
            else:
                by_sig = self._by_signature(blocks)
                if not by_sig:
                    continue
            t_claimed = claimed / 1000.0
            t_est = round(est.t_est_ms / 1000.0, 6)
            sigma = round(est.sigma_ms / 1000.0, 6)
            for sig, bs in by_sig:
                views.append(
                    _NEW_VIEW(node_id, sig, index, seq, t_claimed, t_est, sigma, interp, bs, t)
                )
        if self.fusion is not None:
            self.fusion.observe(views)
        self.clusterer.set_expected(self._expected(t))
        per = L.KEYFRAMES_PER_REPORT
        if len(pairs) == 1:  # the usual report: both key frames of one report period
            (first,) = pairs
            covered = list(range(first, first + per))
        else:
            covered = [i for p in sorted(pairs) for i in range(p, p + per)]  # ascending
        groups = self.clusterer.add(node_id, views, covered, now_ms)
        return self._closed(groups)

    def _by_signature(self, blocks: tuple[Block, ...]) -> list[tuple[int, tuple[Block, ...]]]:
        """A key frame's blocks by signature, (signature, its blocks in PIXY order) in the
        order of each signature's first block; blocks of a signature no PIXY sends are
        counted and left out."""
        if len(blocks) == 1:  # the usual key frame: one robot in view
            sig = blocks[0].signature
            if valid_signature(sig):
                return [(sig, blocks)]
            self.stats.blocks_bad_signature += 1
            return []
        by_sig: dict[int, list[Block]] = {}
        for b in blocks:
            if valid_signature(b.signature):
                by_sig.setdefault(b.signature, []).append(b)
            else:
                self.stats.blocks_bad_signature += 1
        return [(sig, tuple(bs)) for sig, bs in by_sig.items()]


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
