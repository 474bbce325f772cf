"""Test traffic for the core: nodes that follow SPEC.md section 5, built from protocol only.

This is a stand-in for the firmware (like the emulator, it uses nothing of gateway.core):
each `SpecNode` keeps a resonator clock (`millis()` = floor of local ms), applies beacons by
the integer rules of SPEC.md 5.1 / 5.2 and samples key frames by 5.3 (coarse: the first
PIXY frame read with T >= K; fine: the instant its clock reads K). `make_traffic` turns a
run into the frames the gateway would see and write, with their times and the truth.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from dataclasses import dataclass, field

from protocol import layout as L
from protocol.messages import Block, DetectionReport, KeyFrame, SyncBeacon, encode
from protocol.xbee import ReceivePacket, TransmitRequest, TransmitStatus, encode_frame

BAUD = 115200
RETURN_MS = 0.35  # MAC ACK back to the coordinator
LOOP_MAX_MS = 3.0  # node main loop: a beacon is stamped 0..3 ms after its last byte (uniform)


def uart_ms(nbytes: int) -> float:
    return nbytes * 10_000.0 / BAUD


@dataclass
class SpecNode:
    node_id: int
    rate_ppm: float
    boot_ms: float
    phase_ms: float
    fine: bool
    L: int = 0
    G: int = 0
    skew: int = 0
    beacon_seq: int = 0
    beacon_local: int = 0
    pairs: list[tuple[int, int]] = field(default_factory=list)
    seq: int = 0
    synced: bool = False
    not_before_ms: float = -math.inf  # true time of the last beacon receipt

    def local(self, t_ms: float) -> float:
        return (t_ms - self.boot_ms) * (1.0 + self.rate_ppm * 1e-6)

    def millis(self, t_ms: float) -> int:
        return math.floor(self.local(t_ms))

    def true_at_local(self, local_ms: float) -> float:
        return self.boot_ms + local_ms / (1.0 + self.rate_ppm * 1e-6)

    def T(self, lo: int) -> int:
        d = lo - self.L
        return self.G + d + int(d * self.skew / 1_000_000)

    def apply_beacon(self, t_ms: float, b: SyncBeacon) -> None:
        lo = self.millis(t_ms)
        if self.fine and b.flags & L.SB_FLAG_FINE:
            g = b.gateway_time_ms
            if b.flags & L.SB_FLAG_LATENCY:
                g += (b.latency_us + 500) // 1000
            if self.pairs and abs(g - self.T(lo)) > 50:
                self.pairs.clear()
                self.skew = 0
            self.pairs.append((lo, g))
            self.pairs = self.pairs[-L.SKEW_PAIRS :]
            if len(self.pairs) >= 2:
                ln, gn = self.pairs[-1]
                num = sum((li - ln) * ((gi - gn) - (li - ln)) for li, gi in self.pairs)
                den = sum((li - ln) ** 2 for li, _ in self.pairs)
                s = int(1_000_000 * num / den) if den else 0
                if abs(s) > L.SKEW_LIMIT_PPM:
                    self.pairs = self.pairs[-1:]
                else:
                    self.skew = s
            self.L, self.G = self.pairs[-1]
        else:
            self.L, self.G, self.skew = lo, b.gateway_time_ms, 0
        self.beacon_seq = b.beacon_seq
        self.beacon_local = lo
        self.not_before_ms = t_ms
        self.synced = True

    def first_local_with_T_at_least(self, k: int) -> int:
        rate = 1.0 + self.skew * 1e-6
        lo = self.L + math.floor((k - self.G) / rate) - 2
        while self.T(lo) < k:
            lo += 1
        return lo

    def sample(self, k: int) -> tuple[int, float, bool] | None:
        """(claimed ms, true instant ms, interpolated) of the key frame for instant `k`.

        None when the last beacon moved T forward past `k` (the instant is skipped).
        """
        lk = self.first_local_with_T_at_least(k)
        t_k = self.true_at_local(lk)
        if t_k < self.not_before_ms - 25.0:
            return None
        if self.fine:
            return k, max(t_k, self.not_before_ms), True
        t_k = max(t_k, self.not_before_ms)
        n = math.ceil((t_k - self.phase_ms) / L.PIXY_FRAME_PERIOD_MS)
        t_read = self.phase_ms + n * L.PIXY_FRAME_PERIOD_MS
        while self.T(self.millis(t_read)) < k:
            t_read += L.PIXY_FRAME_PERIOD_MS
        return self.T(self.millis(t_read)), t_read, False


@dataclass
class Traffic:
    """Frames in time order: (time s, "rx"|"tx", frame); truth: (node, index) -> true s."""

    items: list[tuple[float, str, object]]
    truth: dict[tuple[int, int], float]
    claimed: dict[tuple[int, int], int]


def make_traffic(
    *,
    n_nodes: int = 4,
    duration_s: float = 60.0,
    fine: bool = True,
    rates_ppm: tuple[float, ...] = (2500.0, -1800.0, 900.0, -3100.0, 400.0),
    loss: float = 0.0,
    dup: float = 0.0,
    reorder_ms: float = 0.0,
    seed: int = 1,
    start_s: float = 1000.0,
    signatures: tuple[int, ...] = (1, 2),
) -> Traffic:
    rng = random.Random(seed)
    loop_rng = random.Random(f"loop:{seed}")  # its own stream: the other draws stay as they were
    start = start_s * 1000.0
    end = start + duration_s * 1000.0
    nodes = [
        SpecNode(
            i + 1,
            rates_ppm[i % len(rates_ppm)],
            start - 30_000.0 * (i + 1),
            rng.uniform(0, 20),
            fine,
        )
        for i in range(n_nodes)
    ]
    items: list[tuple[float, str, object]] = []
    truth: dict[tuple[int, int], float] = {}
    claimed_by: dict[tuple[int, int], int] = {}
    # beacons: unicast rounds every 5 s, node i 20 ms after node i-1
    beacon_arrivals: dict[int, list[tuple[float, SyncBeacon]]] = {n.node_id: [] for n in nodes}
    fid = 0
    seq = 0
    t = start
    while t < end:
        seq += 1
        for i, n in enumerate(nodes):
            tb = t + 20.0 * i
            flags = L.SB_FLAG_FINE | L.SB_FLAG_LATENCY if fine else 0
            probe = SyncBeacon(beacon_seq=seq, gateway_time_ms=0, node_id=n.node_id)
            data0 = encode(probe)
            tx_ms = uart_ms(len(encode_frame(TransmitRequest(1, 0, 0xFFFE, 0, 0, data0))))
            rx_ms = uart_ms(len(encode_frame(ReceivePacket(0x0013A20000000000, 0, 1, data0))))
            lat_est = tx_ms + 2.5 + rx_ms
            b = SyncBeacon(
                beacon_seq=seq,
                gateway_time_ms=math.floor(tb),
                node_id=n.node_id,
                flags=flags,
                slot_offset_ms=100 * i,
                latency_us=round(lat_est * 1000) if fine else 0,
            )
            fid = fid % 255 + 1
            frame = TransmitRequest(fid, 0x0013A20040000000 + n.node_id, 0xFFFE, 0, 0, encode(b))
            items.append((tb / 1000.0, "tx", frame))
            radio = 2.0 + rng.expovariate(1.0)
            arrival = (tb + uart_ms(len(encode_frame(frame))) + radio + rx_ms) + loop_rng.uniform(
                0.0, LOOP_MAX_MS
            )
            status_t = tb + uart_ms(len(encode_frame(frame))) + radio + RETURN_MS + uart_ms(11)
            items.append(
                (status_t / 1000.0, "rx", TransmitStatus(fid, 0x1000 + n.node_id, 0, 0, 0))
            )
            beacon_arrivals[n.node_id].append((arrival, b))
        t += 5000.0
    for i, n in enumerate(nodes):
        arrivals = beacon_arrivals[n.node_id]
        ai = 0
        k0 = int(start // 1000) * 1000 + 1000
        for j0 in range(k0, int(end) - 2000, 1000):
            kfs: list[tuple[int, bool] | None] = []
            for k in (j0, j0 + 500):
                while ai < len(arrivals) and (
                    not n.synced or arrivals[ai][0] <= _read_time(n.sample(k))
                ):
                    n.apply_beacon(*arrivals[ai])
                    ai += 1
                got = n.sample(k) if n.synced else None
                if got is None:
                    kfs.append(None)
                    continue
                c, tt, interp = got
                truth[(n.node_id, c // 500)] = tt / 1000.0
                claimed_by[(n.node_id, c // 500)] = c
                kfs.append((c, interp))
            if kfs[0] is None or kfs[1] is None:
                continue
            flags = L.DR_FLAG_PIXY_OK | L.DR_FLAG_SYNCED | L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID
            if fine:
                flags |= L.DR_FLAG_FINE | L.DR_FLAG_KF0_INTERP | L.DR_FLAG_KF1_INTERP
            blocks = tuple(Block(s, 100 + 10 * i, 50 + s, 10, 12) for s in signatures)
            r = DetectionReport(
                node_id=n.node_id,
                seq=n.seq,
                beacon_seq=n.beacon_seq,
                beacon_local_ms=n.beacon_local,
                flags=flags,
                key_frames=(KeyFrame(kfs[0][0], blocks), KeyFrame(kfs[1][0], blocks)),
                skew_ppm=n.skew,
            )
            n.seq = (n.seq + 1) & 0xFFFF
            send_local = n.first_local_with_T_at_least(j0 + 1000 + 100 * i)
            t_send = n.true_at_local(send_local) + 2.0
            if rng.random() < loss:
                continue
            rx = ReceivePacket(0x0013A20040000000 + n.node_id, 0x1000 + n.node_id, 1, encode(r))
            delay = 3.0 + rng.expovariate(0.5)
            if reorder_ms and rng.random() < 0.1:
                delay += rng.uniform(0, reorder_ms)
            items.append(((t_send + delay) / 1000.0, "rx", rx))
            if rng.random() < dup:
                items.append(((t_send + delay + rng.uniform(5, 300)) / 1000.0, "rx", rx))
    items.sort(key=lambda x: x[0])
    return Traffic(items, truth, claimed_by)


def _read_time(sample: tuple[int, float, bool] | None) -> float:
    return math.inf if sample is None else sample[1]


def steps(pipeline: object, traffic: Traffic) -> Iterator[float]:
    """Run `traffic` through a Pipeline item by item (a tick before each, as `feed`), yielding
    each item's time after it was fed, for checks between items."""
    from gateway.core.pipeline import Pipeline

    assert isinstance(pipeline, Pipeline)
    for t, direction, frame in traffic.items:
        pipeline.tick(t)
        if direction == "rx":
            pipeline.feed_received(t, frame)  # type: ignore[arg-type]
        else:
            pipeline.feed_sent(t, frame)  # type: ignore[arg-type]
        yield t


def feed(pipeline: object, traffic: Traffic) -> list[object]:
    """Run `traffic` through a Pipeline (ticks before each item, then finish)."""
    from gateway.core.pipeline import Pipeline

    assert isinstance(pipeline, Pipeline)
    events: list[object] = []
    for t, direction, frame in traffic.items:
        events.extend(pipeline.tick(t))
        if direction == "rx":
            events.extend(pipeline.feed_received(t, frame))  # type: ignore[arg-type]
        else:
            events.extend(pipeline.feed_sent(t, frame))  # type: ignore[arg-type]
    events.extend(pipeline.finish())
    return events
