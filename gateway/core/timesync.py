"""Time sync: the beacon schedule and a clock model per node (SPEC.md section 5).

What it is for. Nodes stamp key frames with a synchronised time `T` they derive from the
gateway's SyncBeacons. The gateway has to (a) decide when to send which beacon, (b) learn,
for every beacon, when it really left and how long it took to reach the node, and (c) turn
a claimed timestamp back into the node's local clock reading and from there into its best
estimate of the true sampling instant in gateway time.

Modes.
- `coarse` (the paper's): beacons carry the send time only; key-frame timestamps are taken
  as the nodes claim them (`t_est = t_claimed`).
- `fine` (ours, the default): beacons carry the FINE and LATENCY flags, so nodes run the
  integer skew correction of SPEC.md 5.2. On the gateway side each node gets a clock model
  in the FTSP manner: a least-squares line through the recent (node local receipt time,
  true gateway arrival time) pairs, with outlier rejection. The arrival time of a beacon is
  its send time plus a one-way latency estimate: the UART time of the 0x10 frame at the
  gateway, the radio hop (the round trip that the 0x8B Transmit Status times, less both UART
  transfers and the acknowledgement's way back), the UART time of the 0x90 frame at the
  node and the node's mean receive latency (`node_rx_ms`, its main loop; nothing observes
  it). Fine mode wants `broadcast=True`: one transmission reaches every node of the hop at
  the same instant, so the nodes' own clocks, which stamp the key-frame instants, do not
  scatter by each unicast beacon's random radio delay (docs/timesync.md, "Where the spread
  comes from"); this side's estimates are good either way. A key frame's claimed timestamp
  is inverted exactly the way the node computed it (beacon `gateway_time_ms`, `latency_us`,
  the report's `beacon_local_ms` and `skew_ppm`) to get the node's local reading, which the
  clock model maps to gateway time with an uncertainty.

Guarantees. Pure and deterministic: every input carries its time, nothing reads a clock.
Memory is bounded: beacon records, pairs per node and round-trip samples are kept in
fixed-size windows whatever the run length. Nothing here raises on odd input; unknown
beacons fall back to the claimed timestamp with a large uncertainty and are counted.

Not handled: several hops of latency are folded into the one radio estimate; a node whose
report names a beacon sent before the capture began is estimated from its claimed time.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field, replace
from typing import Literal, NamedTuple

from protocol import layout as L
from protocol.messages import DetectionReport, SyncBeacon, encode
from protocol.xbee import ReceivePacket, TransmitRequest, TransmitStatus, encode_frame

__all__ = [
    "BeaconRecord",
    "ClockFit",
    "ClockModel",
    "ClockState",
    "SyncMode",
    "TimeSync",
    "TimesyncConfig",
    "unwrap_u32",
]

SyncMode = Literal["coarse", "fine"]

_U32 = 1 << 32
_HALF = 1 << 31
BROADCAST64 = L.BROADCAST64
UNKNOWN16 = L.UNKNOWN16
_STATUS_FRAME_BYTES = 11  # 0x8B on the wire, AP=2, no escapes (7E 00 07 8B id d16 r s d ck)
_COORDINATOR64_MODEL = 0x0013A20000000000  # the 0x90 at the node names the coordinator


def unwrap_u32(value: int, near: int) -> int:
    """The integer congruent to `value` mod 2**32 closest to `near` (serial arithmetic)."""
    return near + ((value - near + _HALF) % _U32) - _HALF


@dataclass(frozen=True, slots=True)
class TimesyncConfig:
    mode: SyncMode = "fine"
    sync_period_ms: int = L.DEFAULT_SYNC_PERIOD_MS
    broadcast: bool = False
    keyframe_period_ms: int = L.DEFAULT_KEYFRAME_PERIOD_MS
    report_period_ms: int = L.DEFAULT_REPORT_PERIOD_MS
    slot_length_ms: int = L.DEFAULT_SLOT_LENGTH_MS
    baud: int = 115200  # gateway <-> coordinator UART
    node_baud: int = 115200  # node <-> its XBee
    api_mode: int = 2
    beacon_spacing_ms: int = 20  # unicast beacons of one round are spread this far apart
    radio_one_way_ms: float = 2.0  # prior for the radio hop before any 0x8B timing
    ack_return_ms: float = 0.35  # the MAC acknowledgement's way back (turnaround + ACK frame)
    # mean time from the 0x90's last byte at the node to the millis() reading that stamps the
    # beacon: the firmware's main-loop latency (the emulator's paper-room1 draws it uniformly
    # in 0..3 ms). Neither end can see it; unmodelled, every estimate is this much early.
    node_rx_ms: float = 1.5
    # The host side of the serial line: a USB adapter holds received bytes until its buffer
    # fills or its latency timer runs out (FTDI: 16 ms by default, settable down to 1 ms), so
    # the 0x8B that times a beacon is read this late on average, half the timer (the frame
    # ends at a uniformly random phase of it). 0 for a pty or a native UART; docs/timesync.md.
    usb_latency_timer_ms: float = 0.0
    fit_pairs: int = 8  # FTSP keeps 8 pairs
    outlier_ms: float = 2.0  # a pair further than this (and 5 residual RMS) from the line goes
    reset_ms: float = float(
        L.RESYNC_LIMIT_MS
    )  # a pair this far off the model restarts it (SPEC.md 5.2 step 2)
    rtt_samples: int = 16
    beacons_kept: int = 2048  # beacon records (node, seq) kept for reconstruction
    coarse_sigma_ms: float = 10.0  # uncertainty of a claimed timestamp taken as it is
    quantisation_ms: float = 1.0  # millis() resolution at the node


@dataclass(frozen=True, slots=True)
class BeaconRecord:
    """A beacon the gateway sent, as learnt from the frame written to the port."""

    node_id: int  # 255: broadcast
    beacon_seq: int
    gateway_time_ms: int
    latency_us: int
    flags: int
    sent_ms: float  # gateway time of the write, ms (unwrapped)
    uart_tx_ms: float  # UART time of the 0x10 frame at the gateway
    uart_node_ms: float  # UART time of the resulting 0x90 frame at the node
    frame_id: int
    slot_offset_ms: int = L.SB_SLOT_DERIVE
    slot_length_ms: int = L.DEFAULT_SLOT_LENGTH_MS
    report_period_ms: int = L.DEFAULT_REPORT_PERIOD_MS
    rtt_ms: float | None = None  # write -> 0x8B received
    retries: int = 0
    delivered: bool | None = None

    @property
    def node_g_ms(self) -> int:
        """The `G` the node adopts (SPEC.md 5.1 / 5.2 step 1), unwrapped near `sent_ms`."""
        g = unwrap_u32(self.gateway_time_ms, int(self.sent_ms))
        if self.flags & L.SB_FLAG_FINE and self.flags & L.SB_FLAG_LATENCY:
            g += (self.latency_us + 500) // 1000
        return g


@dataclass(frozen=True, slots=True)
class ClockFit:
    """Gateway time (ms) = `g0 + slope * (local - l0)`; `jitter_ms` is the residual RMS."""

    l0: float
    g0: float
    slope: float
    n: int
    jitter_ms: float
    sxx: float
    outliers: int

    def at(self, local_ms: float) -> float:
        return self.g0 + self.slope * (local_ms - self.l0)

    def sigma_ms(self, local_ms: float, floor_ms: float) -> float:
        spread = self.jitter_ms**2 / max(self.n, 1)
        if self.sxx > 0:
            spread += self.jitter_ms**2 * (local_ms - self.l0) ** 2 / self.sxx
        return math.sqrt(spread + floor_ms**2)


@dataclass(frozen=True, slots=True)
class ClockState:
    """What the gateway knows about one node's clock (for health and the API)."""

    node_id: int
    offset_ms: float  # gateway minus local time at the newest pair
    rate_ppm: float  # how much faster gateway time runs than the node's clock
    jitter_ms: float  # residual RMS of the fit
    pairs: int
    beacon_age_s: float | None  # since the newest beacon the node reported using
    synced: bool
    node_skew_ppm: int  # the correction the node says it applies


class ClockModel:
    """Least-squares line through a node's recent (local receipt, true gateway) pairs."""

    __slots__ = ("_fit", "config", "pairs", "resets")

    def __init__(self, config: TimesyncConfig) -> None:
        self.config = config
        self.pairs: deque[tuple[int, float, int]] = deque(maxlen=config.fit_pairs)
        self._fit: ClockFit | None = None
        self.resets = 0

    def add_pair(self, local_ms: int, gateway_ms: float, key: int, prior_ppm: float) -> None:
        """Add (local receipt, gateway arrival) of beacon `key`; replaces an earlier copy."""
        if self.pairs:
            local_ms = unwrap_u32(local_ms, self.pairs[-1][0])
            if any(p[2] == key for p in self.pairs):
                self.pairs = deque((p for p in self.pairs if p[2] != key), self.pairs.maxlen)
            fit = self.fit(prior_ppm)
            if fit is not None and abs(fit.at(local_ms) - gateway_ms) > self.config.reset_ms:
                self.pairs.clear()
                self.resets += 1
        self.pairs.append((local_ms, gateway_ms, key))
        self.pairs = deque(sorted(self.pairs), self.pairs.maxlen)
        self._fit = None

    def unwrap_local(self, local_ms: float) -> float:
        if not self.pairs:
            return local_ms
        ref = self.pairs[-1][0]
        return ref + ((local_ms - ref + _HALF) % _U32) - _HALF

    def fit(self, prior_ppm: float = 0.0) -> ClockFit | None:
        """The line through the pairs, outliers left out; kept until the next `add_pair`
        (whatever `prior_ppm` a later call passes: it matters only for a single pair)."""
        if self._fit is not None:
            return self._fit
        if not self.pairs:
            return None
        ls = [p[0] for p in self.pairs]
        gs = [p[1] for p in self.pairs]
        outliers = 0
        fit = _line(ls, gs, prior_ppm)
        limit = self.config.outlier_ms
        # Leave-one-out: the pair furthest from the line through the others goes, if it is
        # further than `outlier_ms` and 5 residual RMS of that line (a beacon held up by
        # MAC retries or a busy coordinator); at least 3 pairs stay. Only the pairs that can
        # be that far (`_maybe_far`) get the line through the others fitted.
        while len(ls) >= 4:
            worst, worst_res, worst_fit = -1, 0.0, fit
            for i in _maybe_far(ls, gs, fit, limit):
                l0, g0, slope, _, jitter, _ = f = _line(
                    ls[:i] + ls[i + 1 :], gs[:i] + gs[i + 1 :], prior_ppm
                )
                res = abs(gs[i] - (g0 + slope * (ls[i] - l0)))  # ClockFit.at
                if res > max(limit, 5.0 * jitter) and res > worst_res:
                    worst, worst_res, worst_fit = i, res, f
            if worst < 0:
                break
            del ls[worst], gs[worst]
            outliers += 1
            fit = worst_fit
        self._fit = ClockFit(*fit, outliers)
        return self._fit


def _maybe_far(
    ls: list[int], gs: list[float], fit: tuple[float, float, float, int, float, float], limit: float
) -> list[int]:
    """Indices of the points (local ms, gateway ms) whose distance from the line through all
    the others may exceed `limit` ms, in order; `fit` is `_line(ls, gs, ...)`.

    That distance is e / (1 - h) exactly (the deleted residual of least squares: e the
    point's residual from the line through all points, h its leverage 1/n + d^2 / sxx), so
    a point whose e / (1 - h), computed here, stays below `limit` by far more than the
    rounding of either computation (1e-12 of the largest time, a thousand times the error
    of a few roundings) is not an outlier; a point with 1 - h near 0 (the others nearly at
    one local time) or a line that is no fit (sxx 0) is always kept for the exact test.
    """
    l0, g0, slope, n, _, sxx = fit
    if sxx <= 0:
        return list(range(n))
    margin = 1e-12 * (max(map(abs, gs)) + max(map(abs, ls))) + 1e-9
    bound = limit - margin
    out = []
    for i in range(n):
        d = ls[i] - l0
        keep = 1.0 - 1.0 / n - d * d / sxx
        if keep < 0.05 or abs(gs[i] - g0 - slope * d) > bound * keep:
            out.append(i)
    return out


def _line(
    ls: list[int], gs: list[float], prior_ppm: float
) -> tuple[float, float, float, int, float, float]:
    """(l0, g0, slope, n, jitter_ms, sxx) of the least-squares line through the points
    (local ms, gateway ms); ClockFit's fields but the outlier count. Sums over lists rather
    than generators (the same additions in the same order, so the same floats), the centred
    local times computed once: leave-one-out refits call this about n + 1 times per pair."""
    n = len(ls)
    lm = sum(ls) / n
    gm = sum(gs) / n
    dl = [x - lm for x in ls]
    sxx = sum([d**2 for d in dl])
    if n < 2 or sxx <= 0:
        return lm, gm, 1.0 + prior_ppm * 1e-6, n, 0.5, 0.0
    slope = sum([d * (g - gm) for d, g in zip(dl, gs, strict=True)]) / sxx
    ss = sum([(g - gm - slope * d) ** 2 for d, g in zip(dl, gs, strict=True)])
    jitter = math.sqrt(ss / (n - 2)) if n > 2 else 0.5
    return lm, gm, slope, n, max(jitter, 0.3), sxx


@dataclass(frozen=True, slots=True)
class _Estimator:
    """What `TimeSync.estimate` works from for one node, made once and kept until one of its
    inputs changes (the node's beacon records, its mappings, its clock model's pairs): the
    fit, and the mappings with a known beacon as (unwrapped local receipt time, the `G` the
    node adopted, its rate) sorted by local time, with, for each but the first, the previous
    mapping's clock (ms) at its receipt.

    Of a beacon record it uses the flags and what gives `node_g_ms`, never the round-trip
    fields a 0x8B fills in later (`rtt_ms`, `retries`, `delivered`).
    """

    fit: ClockFit | None
    maps: tuple[tuple[float, int, float, BeaconRecord, int], ...]
    clocks: tuple[int, ...]
    # of a fit of two pairs or more, what `estimate` reads of it: (jitter_ms**2, that over
    # n, sxx, l0, g0, slope); None for no fit or a fit of one pair (the first sync period)
    terms: tuple[float, float, float, float, float, float] | None = None


@dataclass(slots=True)
class _NodeSync:
    """Gateway-side sync state of one node (mutable, private to TimeSync)."""

    model: ClockModel
    # beacon_seq -> (beacon_local_ms, skew_ppm) of the mappings the node reported, newest last
    mappings: OrderedDict[int, tuple[int, int]] = field(default_factory=OrderedDict)
    rtt_radio: deque[float] = field(default_factory=lambda: deque(maxlen=16))
    uplink: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=8))
    last_beacon_sent_ms: float | None = None
    last_skew: int = 0
    synced_flag: bool = False
    slot_ms: int = L.SB_SLOT_DERIVE
    # what `estimate` works from, None whenever what it is made of may have changed: the
    # node's (or a broadcast) beacon records, `mappings`, or the clock model's pairs
    estimator: _Estimator | None = None
    # what `_uplink_point` works from under one beacon: (the beacon record, its mapping,
    # the clock model's newest local time that unwraps the mapping, period + the node's
    # slot, the node's G, its rate, the mapping's local time unwrapped); None until then
    uplink_basis: (
        tuple[BeaconRecord, tuple[int, int], int | None, int, int, float, float] | None
    ) = None


class Estimate(NamedTuple):
    """A key frame's estimated true instant (gateway ms) and its standard uncertainty (ms);
    `known_beacon`: the node's beacon was known (else the claimed time, taken as it is).
    A named tuple: one is made per key frame."""

    t_est_ms: float
    sigma_ms: float
    known_beacon: bool


_new_estimate = tuple.__new__  # Estimate(...) without the named tuple's Python-level __new__


@dataclass(slots=True)
class TimesyncStats:
    beacons_sent: int = 0
    statuses_matched: int = 0
    statuses_unmatched: int = 0
    unknown_beacons: int = 0
    pairs_added: int = 0
    stale_mappings: int = 0  # reports naming one beacon with another's receipt time
    rejected_slopes: int = 0  # first-period rates beyond SKEW_LIMIT_PPM, not used


class TimeSync:
    """Beacon scheduler and per-node clock models. See the module docstring."""

    __slots__ = (
        "_beacons",
        "_broadcast_radio",
        "_by_frame_id",
        "_floor_sq",
        "_frame_id",
        "_next_round_ms",
        "_nodes",
        "_pending",
        "_seq",
        "_uart_free_ms",
        "config",
        "stats",
    )

    def __init__(self, config: TimesyncConfig | None = None) -> None:
        self.config = config or TimesyncConfig()
        self._beacons: OrderedDict[tuple[int, int], BeaconRecord] = OrderedDict()
        self._by_frame_id: dict[int, tuple[int, int]] = {}
        self._nodes: dict[int, _NodeSync] = {}
        self._frame_id = 0
        self._seq = 0
        self._next_round_ms: float | None = None
        self._pending: list[tuple[float, int, int, int]] = []  # (due_ms, node, dest64, dest16)
        self._uart_free_ms = -math.inf  # when the gateway's UART finishes what was written
        self._broadcast_radio: deque[float] = deque(maxlen=self.config.rtt_samples)
        self.stats = TimesyncStats()
        # the millis() quantisation's variance (ms^2), the floor of every fine estimate's
        self._floor_sq = (self.config.quantisation_ms / math.sqrt(12.0)) ** 2

    # --- state ---------------------------------------------------------------------------
    def _node(self, node_id: int) -> _NodeSync:
        ns = self._nodes.get(node_id)
        if ns is None:
            ns = _NodeSync(ClockModel(self.config))
            ns.rtt_radio = deque(maxlen=self.config.rtt_samples)
            self._nodes[node_id] = ns
        return ns

    def forget(self, node_id: int) -> None:
        """Drop a node's clock model and pending beacons (the node was silent too long)."""
        self._nodes.pop(node_id, None)
        self._pending = [p for p in self._pending if p[1] != node_id]

    def sizes(self) -> dict[str, int]:
        """Sizes of the growing structures, for memory-boundedness checks."""
        return {
            "beacons": len(self._beacons),
            "frame_ids": len(self._by_frame_id),
            "nodes": len(self._nodes),
            "pending": len(self._pending),
            "pairs": sum(len(n.model.pairs) for n in self._nodes.values()),
            "mappings": sum(len(n.mappings) for n in self._nodes.values()),
            "uplink": sum(len(n.uplink) for n in self._nodes.values()),
        }

    def clock_state(self, node_id: int, now_s: float) -> ClockState | None:
        ns = self._nodes.get(node_id)
        if ns is None:
            return None
        fit = ns.model.fit(ns.last_skew)
        if fit is None or not ns.model.pairs:
            offset = rate = jitter = math.nan
        else:
            lo = ns.model.pairs[-1][0]
            offset = fit.at(lo) - lo
            rate = (fit.slope - 1.0) * 1e6
            jitter = fit.jitter_ms if fit.n > 2 else math.nan
        age = None
        if ns.last_beacon_sent_ms is not None:
            age = now_s - ns.last_beacon_sent_ms / 1000.0
        lost = L.SYNC_LOST_BEACONS * self.config.sync_period_ms / 1000.0
        synced = ns.synced_flag and age is not None and age <= lost
        return ClockState(
            node_id, offset, rate, jitter, len(ns.model.pairs), age, synced, ns.last_skew
        )

    # --- latency ---------------------------------------------------------------------------
    def _uart_ms(self, nbytes: int) -> float:
        return nbytes * 10_000.0 / self.config.baud

    def _radio_one_way_ms(self, node_id: int) -> float:
        """The typical radio hop to a node (or of a broadcast): median of recent clean 0x8B
        timings."""
        ns = self._nodes.get(node_id)
        samples = (
            self._broadcast_radio
            if node_id == L.SB_NODE_BROADCAST
            else (ns.rtt_radio if ns is not None else None)
        )
        if not samples:
            return self.config.radio_one_way_ms
        s = sorted(samples)
        return s[len(s) // 2]

    def latency_estimate_ms(self, rec: BeaconRecord) -> float:
        """One-way latency of beacon `rec`: write -> the node's millis() stamps it.

        The coordinator reports 0x8B once the acknowledgement of the attempt that got
        through is back (a broadcast: once it went on air), so this beacon's own radio time
        is its round trip less the two UART transfers and the acknowledgement's return;
        without a 0x8B, the node's median. Then the 0x90's UART time at the node and the
        node's mean receive latency (`node_rx_ms`).
        """
        one_way = self._radio_one_way_ms(rec.node_id)
        if rec.rtt_ms is not None and rec.delivered:
            one_way = max(0.0, self._radio_ms(rec, rec.rtt_ms))
        return rec.uart_tx_ms + one_way + rec.uart_node_ms + self.config.node_rx_ms

    def _radio_ms(self, rec: BeaconRecord, rtt_ms: float) -> float:
        """The radio hop of a round trip: less both UART transfers, the acknowledgement's way
        back and the host's read delay of the 0x8B (usb_latency_timer_ms / 2)."""
        status = self._uart_ms(_STATUS_FRAME_BYTES)
        host = self.config.usb_latency_timer_ms / 2.0
        return rtt_ms - rec.uart_tx_ms - status - self.config.ack_return_ms - host

    # --- beacons out -----------------------------------------------------------------------
    def due_beacons(self, now_s: float, nodes: list[tuple[int, int, int]]) -> list[TransmitRequest]:
        """Beacons to write now; `nodes` are the known (node_id, src64, src16)."""
        now_ms = now_s * 1000.0
        period = self.config.sync_period_ms
        if self._next_round_ms is None:
            self._next_round_ms = now_ms
        if now_ms >= self._next_round_ms:
            self._seq = self._seq % 0xFFFF + 1
            self._next_round_ms += period
            if self._next_round_ms <= now_ms:  # the shell fell behind: restart the rhythm
                self._next_round_ms = now_ms + period
            start = now_ms
            if self.config.broadcast:
                self._pending.append((start, L.SB_NODE_BROADCAST, BROADCAST64, UNKNOWN16))
            else:
                for i, (nid, a64, a16) in enumerate(sorted(nodes)):
                    self._pending.append((start + i * self.config.beacon_spacing_ms, nid, a64, a16))
        out: list[TransmitRequest] = []
        keep: list[tuple[float, int, int, int]] = []
        ranks = {nid: i for i, (nid, _, _) in enumerate(sorted(nodes))}
        for item in self._pending:
            if item[0] <= now_ms:
                out.append(self._beacon_frame(now_ms, item[1], item[2], item[3], ranks))
            else:
                keep.append(item)
        self._pending = keep
        return out

    def beacon_now(self, now_s: float, node_id: int, src64: int, src16: int) -> TransmitRequest:
        """An immediate beacon for a node that just joined, with a sequence number of its own.

        A report names its beacon by sequence number only, so no node may ever get two
        different beacons with the same number: a node that joins twice in one round (its boot
        NodeStatus, then its first report) would otherwise report a receipt time that the
        gateway pairs with the wrong send time, off by the time between the two beacons.
        """
        self._seq = self._seq % 0xFFFF + 1
        return self._beacon_frame(now_s * 1000.0, node_id, src64, src16, {node_id: 0})

    def _beacon_frame(
        self, now_ms: float, node_id: int, dest64: int, dest16: int, ranks: dict[int, int]
    ) -> TransmitRequest:
        cfg = self.config
        flags = 0
        latency_us = 0
        if cfg.mode == "fine":
            flags = L.SB_FLAG_FINE | L.SB_FLAG_LATENCY
            probe = self._model_record(node_id, now_ms, 0)
            latency_us = min(0xFFFF, round(1000 * self.latency_estimate_ms(probe)))
        slots = max(1, cfg.report_period_ms // cfg.slot_length_ms)
        slot = L.SB_SLOT_DERIVE
        if node_id != L.SB_NODE_BROADCAST and node_id in ranks:
            slot = (ranks[node_id] % slots) * cfg.slot_length_ms
        beacon = SyncBeacon(
            beacon_seq=self._seq,
            gateway_time_ms=math.floor(now_ms) % _U32,
            node_id=node_id,
            flags=flags,
            keyframe_period_ms=cfg.keyframe_period_ms,
            report_period_ms=cfg.report_period_ms,
            slot_offset_ms=slot,
            slot_length_ms=cfg.slot_length_ms,
            sync_period_ms=cfg.sync_period_ms,
            latency_us=latency_us,
        )
        self._frame_id = self._frame_id % 255 + 1
        return TransmitRequest(self._frame_id, dest64, dest16, 0, 0, encode(beacon))

    def _model_record(self, node_id: int, sent_ms: float, frame_id: int) -> BeaconRecord:
        probe = SyncBeacon(beacon_seq=1, gateway_time_ms=0, node_id=max(1, node_id))
        data = encode(probe)
        return self._record(probe, data, sent_ms, frame_id)

    def _record(self, b: SyncBeacon, data: bytes, sent_ms: float, frame_id: int) -> BeaconRecord:
        tx = TransmitRequest(max(frame_id, 1), BROADCAST64, UNKNOWN16, 0, 0, data)
        rx = ReceivePacket(_COORDINATOR64_MODEL, 0, 0x01, data)
        return BeaconRecord(
            node_id=b.node_id,
            beacon_seq=b.beacon_seq,
            gateway_time_ms=b.gateway_time_ms,
            latency_us=b.latency_us,
            flags=b.flags,
            sent_ms=sent_ms,
            uart_tx_ms=self._uart_ms(len(encode_frame(tx, self.config.api_mode))),
            uart_node_ms=len(encode_frame(rx, 2)) * 10_000.0 / self.config.node_baud,
            frame_id=frame_id,
            slot_offset_ms=b.slot_offset_ms,
            slot_length_ms=b.slot_length_ms,
            report_period_ms=b.report_period_ms,
        )

    # --- what went out and what came back ----------------------------------------------------
    def note_write(self, tx_time_s: float, nbytes: int) -> None:
        """Another frame of `nbytes` wire bytes was written (it occupies the UART)."""
        start = max(tx_time_s * 1000.0, self._uart_free_ms)
        self._uart_free_ms = start + self._uart_ms(nbytes)

    def on_beacon_sent(
        self, tx_time_s: float, frame: TransmitRequest, beacon: SyncBeacon
    ) -> BeaconRecord:
        """A beacon was written to the port at `tx_time_s` (live: just now; replay: recorded)."""
        sent_ms = tx_time_s * 1000.0
        rec = self._record(beacon, frame.data, sent_ms, frame.frame_id)
        # frames written back to back queue on the UART: this one ends after those before it
        start = max(sent_ms, self._uart_free_ms)
        rec = replace(rec, uart_tx_ms=start + rec.uart_tx_ms - sent_ms)
        self._uart_free_ms = start + self._uart_ms(len(encode_frame(frame, self.config.api_mode)))
        key = (beacon.node_id, beacon.beacon_seq)
        self._beacons.pop(key, None)
        self._beacons[key] = rec
        self._records_changed(beacon.node_id, beacon.beacon_seq)
        while len(self._beacons) > self.config.beacons_kept:
            old_key, old = self._beacons.popitem(last=False)
            self._records_changed(*old_key)
            if self._by_frame_id.get(old.frame_id) == old_key:
                del self._by_frame_id[old.frame_id]
        if frame.frame_id:
            self._by_frame_id[frame.frame_id] = key
        if beacon.node_id != L.SB_NODE_BROADCAST:
            self._node(beacon.node_id)
        self.stats.beacons_sent += 1
        return rec

    def on_transmit_status(self, rx_time_s: float, status: TransmitStatus) -> BeaconRecord | None:
        """A 0x8B: if it answers a beacon, it times that beacon's round trip."""
        key = self._by_frame_id.pop(status.frame_id, None)
        rec = self._beacons.get(key) if key is not None else None
        if key is None or rec is None or rec.rtt_ms is not None:
            self.stats.statuses_unmatched += 1
            return None
        self.stats.statuses_matched += 1
        rtt = rx_time_s * 1000.0 - rec.sent_ms
        delivered = status.delivery_status == 0
        new = replace(rec, rtt_ms=rtt, retries=status.retries, delivered=delivered)
        self._beacons[key] = new  # the estimators use none of what changed (see _Estimator)
        if delivered and status.retries == 0:
            radio = self._radio_ms(rec, rtt)
            if radio >= 0 and rec.node_id == L.SB_NODE_BROADCAST:
                self._broadcast_radio.append(radio)
            elif radio >= 0:
                self._node(rec.node_id).rtt_radio.append(radio)
        return new

    def _records_changed(self, node_id: int, seq: int) -> None:
        """The beacon record (node_id, seq) came or went (255: a broadcast, every node's):
        the estimators of the nodes with a mapping of that beacon are out of date."""
        if node_id == L.SB_NODE_BROADCAST:
            for each in self._nodes.values():
                if seq in each.mappings:
                    each.estimator = None
        else:
            ns = self._nodes.get(node_id)
            if ns is not None and seq in ns.mappings:
                ns.estimator = None

    def _beacon_for(self, node_id: int, seq: int) -> BeaconRecord | None:
        rec = self._beacons.get((node_id, seq))
        if rec is None:
            rec = self._beacons.get((L.SB_NODE_BROADCAST, seq))
        return rec

    def observe_report(self, report: DetectionReport, rx_time_s: float | None = None) -> None:
        """Learn the (local receipt, gateway arrival) pair and the mapping the report names.

        With `rx_time_s`, the report's own arrival is kept as a weak timing point: the node
        sent it when its T reached its slot, so arrival minus the fitted send time is the
        uplink delay plus the clock model's drift. Only its lower envelope is used, and
        only until a second beacon pair gives the rate (the first sync period).
        """
        ns = self._node(report.node_id)
        if report.flags & L.DR_FLAG_FIRST and report.seq == 0:
            ns.mappings.clear()
            ns.estimator = None
            ns.uplink.clear()
        ns.last_skew = report.skew_ppm
        ns.synced_flag = bool(report.flags & L.DR_FLAG_SYNCED)
        if report.beacon_seq == 0:
            return
        key = report.beacon_seq
        rec = self._beacon_for(report.node_id, key)
        received = report.beacon_local_ms
        known = ns.mappings.get(key)
        # The mappings' receipt times are distinct (one is only added when no other mapping
        # has its receipt time, and never changes), so a report that repeats its beacon's
        # known mapping, as all but the first under a beacon do, needs no search.
        if (known is None or known[0] != received) and any(
            lo == received and k != key for k, (lo, _) in ns.mappings.items()
        ):
            # another beacon's receipt time under this beacon's number: a node that breaks
            # SPEC.md 5.3 (the emulator's model did, before it named the beacon of the
            # pending report); that pair would be wrong, skip it and count it
            self.stats.stale_mappings += 1
            return
        if known is None:
            ns.mappings[key] = (received, report.skew_ppm)
            ns.estimator = None
            while len(ns.mappings) > L.SKEW_PAIRS:
                ns.mappings.popitem(last=False)
            if rec is None:
                self.stats.unknown_beacons += 1
            else:
                ns.last_beacon_sent_ms = rec.sent_ms
                arrival = rec.sent_ms + self.latency_estimate_ms(rec)
                ns.model.add_pair(received, arrival, key, report.skew_ppm)
                ns.estimator = None
                self.stats.pairs_added += 1
        if rx_time_s is not None and rec is not None:
            self._uplink_point(ns, report, rec, rx_time_s * 1000.0)

    def _uplink_point(
        self, ns: _NodeSync, r: DetectionReport, rec: BeaconRecord, rx_ms: float
    ) -> None:
        if r.flags & L.DR_FLAG_KF0_VALID:
            first = r.key_frames[0]
        elif r.flags & L.DR_FLAG_KF1_VALID:
            first = r.key_frames[1]
        else:
            return
        period = self.config.report_period_ms
        claimed = unwrap_u32(first.time_ms, int(rx_ms))
        mapping = ns.mappings[r.beacon_seq]
        pairs = ns.model.pairs
        ref = pairs[-1][0] if pairs else None  # what ClockModel.unwrap_local unwraps near
        basis = ns.uplink_basis
        if basis is None or basis[0] is not rec or basis[1] is not mapping or basis[2] != ref:
            local, skew = mapping
            rate = 1.0 + (skew * 1e-6 if rec.flags & L.SB_FLAG_FINE else 0.0)
            basis = ns.uplink_basis = (
                rec,
                mapping,
                ref,
                period + _slot_for(rec, r.node_id),
                rec.node_g_ms,
                rate,
                ns.model.unwrap_local(local),
            )
        _, _, _, after_start, g, rate, l_mapped = basis
        send_t = (claimed // period) * period + after_start  # period start + period + slot
        l_send = l_mapped + math.ceil((send_t - g) / rate)
        ns.uplink.append((l_send, rx_ms))

    def _first_period_slope(self, ns: _NodeSync, fit: ClockFit) -> float | None:
        """Rate from the lower envelope of the uplink delays after the only pair, if enough."""
        pts = [(lo, g - fit.at(lo)) for lo, g in ns.uplink if lo > fit.l0]
        if len(pts) < 3 or pts[-1][0] - pts[0][0] < 2000:
            return None
        pts.append((fit.l0, min(d for _, d in pts)))  # the pair itself anchors the line
        for _ in range(3):
            n = len(pts)
            xm = sum(p[0] for p in pts) / n
            ym = sum(p[1] for p in pts) / n
            sxx = sum((p[0] - xm) ** 2 for p in pts)
            if sxx <= 0 or n < 3:
                return None
            b = sum((p[0] - xm) * (p[1] - ym) for p in pts) / sxx
            below = [p for p in pts if p[1] - ym - b * (p[0] - xm) <= 0]
            if len(below) < 3:
                break
            pts = below
        slope = fit.slope + b
        # A rate further from 1 than any clock the SPEC accepts (SKEW_LIMIT_PPM) is a bad
        # envelope (one report stamped far off its instant, say), not the node's crystal.
        if abs(slope - 1.0) > L.SKEW_LIMIT_PPM * 1e-6:
            self.stats.rejected_slopes += 1
            return None
        return slope

    def _estimator(self, ns: _NodeSync, node_id: int) -> _Estimator:
        """The node's fit and its mappings with a known beacon, by local time (see
        _Estimator); made when `ns.estimator` was cleared, else the kept one."""
        est = ns.estimator
        if est is not None:
            return est
        fit = ns.model.fit(ns.last_skew)
        found: list[tuple[float, BeaconRecord, int]] = []
        for seq, (received, skew) in ns.mappings.items():
            rec = self._beacon_for(node_id, seq)
            if rec is not None:
                found.append((ns.model.unwrap_local(received), rec, skew))
        found.sort(key=lambda m: m[0])
        maps = []
        for local, beacon, skew in found:
            rate = 1.0 + (skew * 1e-6 if beacon.flags & L.SB_FLAG_FINE else 0.0)
            maps.append((local, beacon.node_g_ms, rate, beacon, skew))
        clocks: list[int] = []
        for i in range(1, len(maps)):
            l_new = maps[i][0]
            l_old, g_old, _, rec_old, skew_old = maps[i - 1]
            d = int(l_new - l_old)
            fine = rec_old.flags & L.SB_FLAG_FINE
            clocks.append(g_old + d + (int(d * skew_old / 1_000_000) if fine else 0))
        terms = None
        if fit is not None and fit.n >= 2:
            j2 = fit.jitter_ms**2
            terms = (j2, j2 / max(fit.n, 1), fit.sxx, fit.l0, fit.g0, fit.slope)
        est = ns.estimator = _Estimator(fit, tuple(maps), tuple(clocks), terms)
        return est

    def estimate(
        self, node_id: int, claimed_ms: int, now_ms: int, *, interpolated: bool = False
    ) -> Estimate:
        """Estimated true instant (gateway ms) of a key frame claimed at `claimed_ms` (u32).

        The mapping the node used is the newest one unless the previous mapping's clock had
        already reached the claimed time at this one's receipt (the frame was read before the
        beacon arrived), and so on back. A frame read at local `millis() == l` was read
        somewhere in [l, l + 1) ms, like the beacon receipts the model is fitted on, so the
        two roundings cancel. An interpolated frame stands for the instant the node's clock
        turned to K, the start of that millisecond, so it is half a millisecond earlier than
        the fit's reading of it.
        """
        claimed = now_ms + ((claimed_ms - now_ms + _HALF) % _U32) - _HALF  # unwrap_u32
        cfg = self.config
        if cfg.mode == "coarse":
            return Estimate(float(claimed), cfg.coarse_sigma_ms, True)
        ns = self._nodes.get(node_id)
        if ns is None:
            return Estimate(float(claimed), cfg.coarse_sigma_ms, False)
        est = ns.estimator or self._estimator(ns, node_id)
        fit, maps, clocks = est.fit, est.maps, est.clocks
        if fit is None or not maps:
            return Estimate(float(claimed), cfg.coarse_sigma_ms, False)
        i = len(maps) - 1
        while i > 0 and not clocks[i - 1] < claimed:
            i -= 1
        local, g, rate, _, _ = maps[i]
        l_node = local + (claimed - g) / rate
        if interpolated:
            l_node -= 0.5
        # ClockFit.sigma_ms with the quantisation floor, the same operations in the same order
        terms = est.terms
        if terms is not None:  # the usual fit (two pairs or more), its numbers at hand
            j2, spread, sxx, l0, g0, rate_g = terms
            if sxx > 0:
                spread += j2 * (l_node - l0) ** 2 / sxx
            return _new_estimate(
                Estimate, (g0 + rate_g * (l_node - l0), math.sqrt(spread + self._floor_sq), True)
            )
        j2 = fit.jitter_ms**2
        spread = j2 / max(fit.n, 1)
        if fit.sxx > 0:
            spread += j2 * (l_node - fit.l0) ** 2 / fit.sxx
        sigma = math.sqrt(spread + self._floor_sq)
        if fit.n < 2:
            slope = self._first_period_slope(ns, fit)
            if slope is not None:
                fit = ClockFit(fit.l0, fit.g0, slope, 1, fit.jitter_ms, 0.0, 0)
            sigma = math.hypot(sigma, 2.0)
        return Estimate(fit.g0 + fit.slope * (l_node - fit.l0), sigma, True)


def _slot_for(rec: BeaconRecord, node_id: int) -> int:
    return L.slot_for(node_id, rec.slot_offset_ms, rec.slot_length_ms, rec.report_period_ms)
