"""A camera node's firmware, as protocol/SPEC.md section 5 defines it (coarse and fine mode).

This is a model of firmware/arduino/src/node.cpp at the level the gateway can observe: the same
clock arithmetic (5.1, 5.2, in integers with C truncation), the same key-frame rule (5.3: the
first PIXY frame read with T >= K, claimed at T in coarse mode or interpolated to K in fine
mode), the same report schedule (period j sent when T >= 1000 (j + 1) + slot), NodeStatus at
boot and every minute, and the firmware's documented interpretations (an invalid key frame keeps
the time of its instant; a key frame with no PIXY frame 22 ms after K is valid and empty; a
beacon moving T back by more than 50 ms, or the first beacon, restarts the schedule).

The firmware's main loop is modelled by events: a PIXY frame read (every 20 ms on the PIXY's own
free-running clock, plus SPI read time and loop jitter), a beacon parsed from the node UART, and
a wake-up at the true time the synchronised clock reaches the next deadline. A PIXY frame whose
T is more than INTERP_MAX_GAP_MS before the next instant can matter to nothing, so its blobs are
not computed (this only saves time; it changes no output).
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from gateway.emulator.camera import BlobModel, CameraEffects, CameraModel, detect
from gateway.emulator.clock import NodeClock
from gateway.emulator.sim import Sim
from gateway.emulator.world import Robot
from protocol import layout as L
from protocol import messages as M

EMPTY_AFTER_MS = L.EMPTY_AFTER_MS
EPOCH_JUMP_BACK_MS = L.EPOCH_JUMP_BACK_MS
BOOT_STATUS_DELAY_MS = L.BOOT_STATUS_DELAY_MS
RESYNC_LIMIT_MS = L.RESYNC_LIMIT_MS
FW_MAJOR, FW_MINOR = 1, 0


def cdiv(a: int, b: int) -> int:
    """Integer division truncating toward zero, like C."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


def rdiv(num: int, den: int) -> int:
    """num / den (den > 0) rounded half away from zero, SPEC.md 5.3: the half span takes the
    sign of the numerator, so a block moving left or up rounds exactly like one moving right
    or down (rdiv(-n, d) == -rdiv(n, d)); a fixed +half truncated toward zero would pull every
    negative quotient up by as much as 1."""
    half = den // 2
    return cdiv(num + half if num >= 0 else num - half, den)


# atan(2^-i) in units of 1e-4 rad / 16: the firmware's CORDIC table (src/node.cpp).
ATAN_TABLE = (125664, 74184, 39197, 19897, 9987, 4998, 2500, 1250, 625, 312, 156, 78, 39, 20, 10, 5)


def atan_ratio(y: int, x: int) -> int:
    """atan(y / x) for x > 0 in 1e-4 rad, by the firmware's 16 integer CORDIC steps."""
    x <<= 8
    y <<= 8
    z = 0
    for i, a in enumerate(ATAN_TABLE):
        xs, ys = x >> i, y >> i  # arithmetic shifts, as the AVR's on int32
        if y > 0:
            x, y, z = x + ys, y - xs, z + a
        else:
            x, y, z = x - ys, y + xs, z - a
    return cdiv(z + 8, 16) if z >= 0 else cdiv(z - 8, 16)


def marker_observation(block: M.Block, focal_dpx: int) -> M.VisionEntry | None:
    """Range and bearing of a node marker's block, as the firmware computes them (SPEC.md 5.5,
    a CMUcam5: centre column 160)."""
    if block.height == 0 or focal_dpx == 0:
        return None
    den = 10 * block.height
    range_mm = min(0xFFFF, (focal_dpx * L.MARKER_DIAMETER_MM + den // 2) // den)
    return M.VisionEntry(range_mm, atan_ratio(10 * (160 - block.x), focal_dpx))


def s32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v & 0x80000000 else v


class SyncClock:
    """The node's synchronised clock T(lm), SPEC.md 5.1 and 5.2, exactly as the firmware does it."""

    __slots__ = ("G", "L", "fine", "has_beacon", "pairs", "skew_ppm")

    def __init__(self) -> None:
        self.L = 0
        self.G = 0
        self.skew_ppm = 0
        self.pairs: list[tuple[int, int]] = []
        self.has_beacon = False
        self.fine = False

    def now(self, lm: int) -> int:
        if not self.has_beacon:
            return lm & 0xFFFFFFFF
        d = s32(lm - self.L)
        corr = cdiv(d * self.skew_ppm, 1_000_000)
        return (self.G + d + corr) & 0xFFFFFFFF

    def local_at(self, T: float) -> float:
        """The (real-valued) local time at which T reads `T` (inverse of now, no rounding)."""
        if not self.has_beacon:
            return T
        return self.L + (T - self.G) / (1.0 + self.skew_ppm * 1e-6)

    def apply(
        self, lm: int, gateway_ms: int, fine: bool, latency_valid: bool, latency_us: int
    ) -> None:
        if not fine:
            self.L, self.G, self.skew_ppm, self.pairs = lm, gateway_ms, 0, []
            self.fine = False
            self.has_beacon = True
            return
        G = (gateway_ms + (latency_us + 500) // 1000 if latency_valid else gateway_ms) & 0xFFFFFFFF
        if self.pairs and abs(s32(G - self.now(lm))) > RESYNC_LIMIT_MS:
            self.pairs = []
            self.skew_ppm = 0
        self.pairs.append((lm, G))
        del self.pairs[: -L.SKEW_PAIRS]
        if len(self.pairs) >= 2:
            self._fit()
        self.L, self.G = lm, G
        self.fine = True
        self.has_beacon = True

    def _fit(self) -> None:
        ln, gn = self.pairs[-1]
        num = den = 0
        for li, gi in self.pairs[:-1]:
            dl = s32(li - ln)
            e = s32((gi - gn) - dl)
            num += dl * e
            den += dl * dl
        if den == 0:
            return
        skew = cdiv(1_000_000 * num, den)
        if abs(skew) > L.SKEW_LIMIT_PPM:
            self.pairs = [self.pairs[-1]]
            return
        self.skew_ppm = skew


def interpolate(
    prev: list[M.Block], t_prev: int, cur: list[M.Block], t_new: int, K: int
) -> list[M.Block] | None:
    """SPEC.md 5.3 fine-mode interpolation of `cur` to K; None when it cannot interpolate."""
    span = s32(t_new - t_prev)
    if not prev or span <= 0 or span > L.INTERP_MAX_GAP_MS:
        return None
    part = s32(K - t_prev)
    out = []
    for n in cur:
        best = None
        best_dist = 0
        for p in prev:
            if p.signature != n.signature:
                continue
            dist = abs(n.x - p.x) + abs(n.y - p.y)
            if best is None or dist < best_dist:
                best, best_dist = p, dist
        if best is None:
            out.append(n)
            continue
        x = best.x + rdiv((n.x - best.x) * part, span)
        y = best.y + rdiv((n.y - best.y) * part, span)
        out.append(M.Block(n.signature, max(0, x), max(0, y), n.width, n.height, n.angle))
    return out


@dataclass(slots=True)
class _Pending:
    j: int
    flags: int = 0
    beacon_seq: int = 0
    beacon_local_ms: int = 0
    skew_ppm: int = 0
    times: list[int] = field(default_factory=lambda: [0, 0])
    blocks: list[tuple[M.Block, ...]] = field(default_factory=lambda: [(), ()])
    dropped: list[int] = field(default_factory=lambda: [0, 0])


@dataclass(slots=True)
class NodeConfig:
    node_id: int
    address64: int
    address16: int
    camera: CameraModel | None
    clock: NodeClock
    join_us: int
    pixy_phase_us: int
    pixy_rate_ppm: float = 0.0
    pixy_read_us: int = 1500
    baud: int = 115200
    blob_model: BlobModel = field(default_factory=BlobModel)
    detections: bool = True  # thesis-grid nodes send ranging/vision instead
    effects: CameraEffects | None = None  # hard-room effects (camera.py); None: none
    markers: tuple[tuple[float, float, float], ...] = ()  # other nodes' markers (SPEC.md 5.5)
    focal_dpx: int = L.DEFAULT_FOCAL_DPX  # EEPROM bytes 1-2: the camera's fx in 0.1 px


class CameraNode:
    """One node: schedules its own events on `sim`, hands RF data to `transmit`."""

    def __init__(
        self,
        sim: Sim,
        cfg: NodeConfig,
        robots: list[Robot],
        rng: random.Random,
        transmit: Callable[[CameraNode, bytes], int],
        truth: Callable[[dict[str, Any]], None],
    ) -> None:
        self.sim = sim
        self.cfg = cfg
        self.robots = robots
        self.rng = rng
        self._transmit = transmit  # returns the true time the node's UART is free again
        self._truth = truth
        self.clock = SyncClock()
        self.schedule = M.SyncBeacon(0, 0, node_id=cfg.node_id)
        self.slot = self.schedule.slot_for(cfg.node_id)
        self.next_kf = 0
        self.next_report = 0
        self.reports: dict[int, _Pending] = {}
        self.last_beacon_l = 0
        self.last_pixy_l = 0
        self.have_pixy = False
        self.prev_blocks: list[M.Block] = []
        self.prev_T = 0
        self.seq = 0
        self.status_seq = 0
        self.beacon_seq = 0
        self.reports_sent = 0
        self.tx_failures = 0
        self.beacons_received = 0
        self.pixy_frames = 0
        self.frame_id = 0
        self.joined = False
        self.boot_status_sent = False
        self.status_due = False
        self.first_report = True
        self.last_status_l = 0
        self.tx_free_us = 0
        self._wake_gen = 0
        self.extra_messages: list[bytes] = []  # queued non-detection messages (thesis grid)
        self._pixy_k = 0
        # node markers seen (SPEC.md 5.5): the latest frame's, when, and the VisionReport rate
        self.vision: tuple[M.VisionEntry, ...] = ()
        self.vision_seen_l = 0
        self.vision_sent_l: int | None = None
        self.vision_seq = 0
        self.vision_due = False

    # --- lifecycle ------------------------------------------------------------------------
    def boot(self) -> None:
        t = self.cfg.clock.boot_us
        self.sim.at(t, self._on_boot)

    def _on_boot(self) -> None:
        self._restart_schedule(self.clock.now(self._millis()))
        self.sim.at(self.cfg.join_us, self._on_joined)
        if self.cfg.detections and self.cfg.camera is not None:
            self._schedule_pixy()
        self._loop()

    def _on_joined(self) -> None:
        self.joined = True  # the node's XBee reports 0x8A "joined"
        self._loop()

    def _millis(self) -> int:
        return self.cfg.clock.millis(self.sim.now_us)

    # --- PIXY -----------------------------------------------------------------------------
    def _pixy_time(self, k: int) -> int:
        period = L.PIXY_FRAME_PERIOD_MS * 1000 * (1.0 + self.cfg.pixy_rate_ppm * 1e-6)
        return (
            self.cfg.clock.boot_us
            + self.cfg.pixy_phase_us
            + int(k * period)
            + self.cfg.pixy_read_us
        )

    def _schedule_pixy(self) -> None:
        self._pixy_k += 1
        t = self._pixy_time(self._pixy_k) + self.cfg.clock.loop_delay_us(self.rng)
        self.sim.at(t, self._on_pixy_read)

    def _on_pixy_read(self) -> None:
        self._schedule_pixy()
        lm = self._millis()
        T = self.clock.now(lm)
        K = self.next_kf * self.schedule.keyframe_period_ms
        if s32(T - K) < -L.INTERP_MAX_GAP_MS:
            return  # cannot be a key frame nor the frame before one
        cam = self.cfg.camera
        assert cam is not None
        t = self.sim.now_us / 1e6
        helmets = [(r.signature, r.position(t), r.helmet_radius) for r in self.robots]
        radius = L.MARKER_DIAMETER_MM / 2000.0
        helmets += [(L.MARKER_SIGNATURE, m, radius) for m in self.cfg.markers]
        blobs = detect(
            cam, helmets, self.cfg.blob_model, self.rng, self.cfg.effects, self.sim.now_us
        )
        if not blobs:
            return  # a PIXY that sees nothing sends idle words: no frame is read
        if self.cfg.markers:
            self._keep_markers([b for b in blobs if b.signature == L.MARKER_SIGNATURE], lm)
            blobs = [b for b in blobs if b.signature != L.MARKER_SIGNATURE]
        self.pixy_frames += 1
        self.have_pixy = True
        self.last_pixy_l = lm
        cur = [M.Block(b.signature, b.x, b.y, b.width, b.height) for b in blobs]
        dropped = min(15, max(0, len(cur) - L.BLOCKS_PER_KEYFRAME))
        cur = cur[: L.BLOCKS_PER_KEYFRAME]
        if s32(T - K) >= 0:
            interp = (
                interpolate(self.prev_blocks, self.prev_T, cur, T, K) if self.clock.fine else None
            )
            if interp is not None:
                t_true = self.cfg.clock.true_us_at_local_ms(self.clock.local_at(K))
                self._sample(K, True, interp, dropped, int(t_true))
            else:
                self._sample(T, False, cur, dropped, self.sim.now_us)
        self.prev_blocks = cur
        self.prev_T = T
        self._loop()

    def _keep_markers(self, blobs: list[Any], lm: int) -> None:
        kept = [
            e
            for b in blobs[: L.MARKERS_PER_FRAME]
            if (
                e := marker_observation(
                    M.Block(b.signature, b.x, b.y, b.width, b.height), self.cfg.focal_dpx
                )
            )
            is not None
        ]
        if kept:
            self.vision = tuple(kept)
            self.vision_seen_l = lm

    # --- key frames and reports -----------------------------------------------------------
    def _restart_schedule(self, T: int) -> None:
        P = self.schedule.keyframe_period_ms
        self.next_kf = T // P + (1 if T % P else 0)
        self.next_report = self.next_kf // L.KEYFRAMES_PER_REPORT
        self.reports.clear()

    def _report_for(self, j: int) -> _Pending:
        r = self.reports.get(j)
        if r is None:
            r = _Pending(
                j,
                L.DR_FLAG_SYNCED,  # cleared by a key frame sampled while not synced (SPEC 5.3)
                self.beacon_seq,
                self.clock.L if self.clock.has_beacon else 0,
                self.clock.skew_ppm,
            )
            K0 = j * self.schedule.report_period_ms
            r.times = [K0, K0 + self.schedule.keyframe_period_ms]
            self.reports[j] = r
        return r

    def _sample(
        self, claimed: int, interp: bool, blocks: list[M.Block], dropped: int, t_true_us: int
    ) -> None:
        index = claimed // self.schedule.keyframe_period_ms
        r = self._report_for(index // L.KEYFRAMES_PER_REPORT)
        k = index % L.KEYFRAMES_PER_REPORT
        r.times[k] = claimed
        r.blocks[k] = tuple(blocks)
        r.dropped[k] = dropped
        r.flags |= L.DR_FLAG_KF0_VALID if k == 0 else L.DR_FLAG_KF1_VALID
        if interp:
            r.flags |= L.DR_FLAG_KF0_INTERP if k == 0 else L.DR_FLAG_KF1_INTERP
        if not self._live_flags(self._millis()) & L.DR_FLAG_SYNCED:
            r.flags &= ~L.DR_FLAG_SYNCED
        r.beacon_seq = self.beacon_seq
        r.beacon_local_ms = self.clock.L if self.clock.has_beacon else 0
        r.skew_ppm = self.clock.skew_ppm
        self.next_kf = index + 1
        self._truth(
            {
                "type": "keyframe",
                "node": self.cfg.node_id,
                "index": index,
                "t_claimed": claimed / 1000.0,
                "t_true": t_true_us / 1e6,
            }
        )

    def _live_flags(self, lm: int) -> int:
        flags = 0
        if self.have_pixy and (lm - self.last_pixy_l) <= self.schedule.keyframe_period_ms:
            flags |= L.DR_FLAG_PIXY_OK
        if (
            self.clock.has_beacon
            and (lm - self.last_beacon_l) <= L.SYNC_LOST_BEACONS * self.schedule.sync_period_ms
        ):
            flags |= L.DR_FLAG_SYNCED
        if self.clock.fine:
            flags |= L.DR_FLAG_FINE
        return flags

    def _loop(self) -> None:
        """One pass of the firmware's main loop after an event, then sleep until the next deadline."""
        now = self.sim.now_us
        lm = self._millis()
        T = self.clock.now(lm)
        P = self.schedule.keyframe_period_ms
        if self.cfg.detections and s32(T - self.next_kf * P) >= EMPTY_AFTER_MS:
            self._sample(T, False, [], 0, now)
        if now >= self.tx_free_us:
            due = (self.next_report + 1) * self.schedule.report_period_ms + self.slot
            if self.cfg.detections and s32(T - due) >= 0:
                self._send_report(self.next_report, lm)
                self.next_report += 1
                if self.boot_status_sent and lm - self.last_status_l >= L.STATUS_PERIOD_MS:
                    self.status_due = True
                if (
                    self.vision
                    and lm - self.vision_seen_l <= L.VISION_MAX_AGE_MS
                    and (
                        self.vision_sent_l is None or lm - self.vision_sent_l >= L.VISION_PERIOD_MS
                    )
                ):
                    self.vision_due = True  # SPEC.md 5.5: right after this report
            elif not self.boot_status_sent and (self.joined or lm >= BOOT_STATUS_DELAY_MS):
                self._send_status(lm)
                self.boot_status_sent = True
            elif self.status_due:
                self._send_status(lm)
                self.status_due = False
            elif self.vision_due:
                report = M.VisionReport(self.cfg.node_id, self.vision_seq, self.vision)
                self._send(M.encode(report))
                self.vision_seq = (self.vision_seq + 1) & 0xFFFF
                self.vision_sent_l = lm
                self.vision_due = False
            elif self.extra_messages:
                self._send(self.extra_messages.pop(0))
        self._schedule_wake()

    def _schedule_wake(self) -> None:
        self._wake_gen += 1
        gen = self._wake_gen
        now = self.sim.now_us
        never = 1 << 62
        t = never
        if now < self.tx_free_us:
            t = self.tx_free_us
        elif not self.boot_status_sent:
            t = math.ceil(self.cfg.clock.true_us_at_local_ms(BOOT_STATUS_DELAY_MS))
        if self.cfg.detections:
            P = self.schedule.keyframe_period_ms
            l_now = self._millis()
            for target in (
                self.next_kf * P + EMPTY_AFTER_MS,
                (self.next_report + 1) * self.schedule.report_period_ms + self.slot,
            ):
                # millis() must have reached the local time at which T reads `target`
                local = max(l_now + 1, math.ceil(self.clock.local_at(target)))
                t = min(t, math.ceil(self.cfg.clock.true_us_at_local_ms(local)))
        if t >= never:
            return
        t = max(t, now + 1) + self.cfg.clock.loop_delay_us(self.rng)
        self.sim.at(t, self._wake, gen)

    def _wake(self, gen: int) -> None:
        if gen == self._wake_gen:
            self._loop()

    def poll(self) -> None:
        """One pass of the main loop now (the engine added `extra_messages` to send)."""
        self._loop()

    def next_frame_id(self) -> int:
        """The frame id of the node's next 0x10 (1..255, never 0: 0 asks for no 0x8B)."""
        self.frame_id = self.frame_id % 255 + 1
        return self.frame_id

    def _send(self, rf: bytes) -> None:
        self.tx_free_us = self._transmit(self, rf)

    def _send_report(self, j: int, lm: int) -> None:
        r = self._report_for(j)
        del self.reports[j]
        live = self._live_flags(lm)
        sampled = r.flags & (L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID)
        synced = (r.flags if sampled else live) & L.DR_FLAG_SYNCED  # SPEC.md 5.3
        flags = ((r.flags | live) & ~L.DR_FLAG_SYNCED) | synced
        flags |= L.DR_FLAG_FIRST if self.first_report else 0
        kfs = tuple(
            M.KeyFrame(r.times[k] & 0xFFFFFFFF, r.blocks[k], r.dropped[k]) for k in range(2)
        )
        report = M.DetectionReport(
            self.cfg.node_id,
            self.seq,
            r.beacon_seq & 0xFFFF,  # the beacon whose L and skew the report carries (5.3)
            r.beacon_local_ms & 0xFFFFFFFF,
            flags,
            (kfs[0], kfs[1]),
            r.skew_ppm,
        )
        self._send(M.encode(report))
        self.seq = (self.seq + 1) & 0xFFFF
        self.reports_sent += 1
        self.first_report = False

    def _send_status(self, lm: int) -> None:
        status = M.NodeStatus(
            node_id=self.cfg.node_id,
            seq=self.status_seq,
            flags=self._live_flags(lm),
            fw_major=FW_MAJOR,
            fw_minor=FW_MINOR,
            uptime_ms=lm & 0xFFFFFFFF,
            free_ram=612,
            pixy_type=L.PIXY_CMUCAM5
            if self.have_pixy or self.cfg.camera is not None
            else L.PIXY_NONE,
            reset_cause=0x01,
            reports_sent=self.reports_sent & 0xFFFF,
            tx_failures=self.tx_failures & 0xFFFF,
            beacons_received=self.beacons_received & 0xFFFF,
            pixy_errors=0,
            pixy_frames=self.pixy_frames & 0xFFFF,
        )
        self._send(M.encode(status))
        self.status_seq = (self.status_seq + 1) & 0xFFFF
        self.last_status_l = lm

    def tx_done(self, success: bool) -> None:
        """The node's XBee answered 0x8B for our last frame."""
        if not success:
            self.tx_failures += 1

    # --- beacons --------------------------------------------------------------------------
    def beacon_parsed(self, rf: bytes) -> None:
        """A 0x90 frame from the node's XBee has been parsed completely (after loop jitter)."""
        try:
            b = M.decode(rf)
        except M.DecodeError:
            return
        if not isinstance(b, M.SyncBeacon):
            return
        if b.node_id not in (self.cfg.node_id, L.SB_NODE_BROADCAST):
            return
        lm = self._millis()
        had = self.clock.has_beacon
        periods_changed = (
            b.keyframe_period_ms != self.schedule.keyframe_period_ms
            or b.report_period_ms != self.schedule.report_period_ms
        )
        before = self.clock.now(lm)
        self.clock.apply(
            lm,
            b.gateway_time_ms,
            bool(b.flags & L.SB_FLAG_FINE),
            bool(b.flags & L.SB_FLAG_LATENCY),
            b.latency_us,
        )
        after = self.clock.now(lm)
        self.schedule = b
        self.slot = b.slot_for(self.cfg.node_id)
        self.beacon_seq = b.beacon_seq
        self.last_beacon_l = lm
        self.beacons_received += 1
        jump = s32(after - before)
        if (
            not had
            or periods_changed
            or jump < -EPOCH_JUMP_BACK_MS
            or jump > L.EPOCH_JUMP_FORWARD_REPORTS * b.report_period_ms
        ):
            self._restart_schedule(after)
        else:
            K = self.next_kf * b.keyframe_period_ms
            if s32(before - K) < 0 and s32(after - K) >= 0:
                self.next_kf = after // b.keyframe_period_ms + 1
        self._loop()
