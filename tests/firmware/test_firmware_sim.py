"""The real firmware ELF in simavr (firmware/arduino/sim/harness.c) against real beacons.

One node, its resonator 1500 ppm fast, runs 12 simulated seconds, once with a CMUcam5 and once
with a Pixy2 on its SPI (the same ELF: it finds out which camera it has by itself). The XBee side feeds it the
fine-mode SyncBeacons the gateway's timesync (gateway/core/timesync.py) schedules, every 2 s,
as the coordinator delivers them: 0x90 frames (AP=2); the PIXY side shows a scene that
changes every 500 ms, halfway between key-frame instants, so the blocks of each instant are
known exactly. Everything the node transmits must decode with `protocol`; key frames must
sit on the synchronised 500 ms instants (SPEC.md 5.3); reports must leave in the node's slot.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from gateway.core.timesync import TimeSync, TimesyncConfig
from gateway.emulator.firmware_node import FirmwareNode
from protocol import layout as L
from protocol import xbee
from protocol.messages import Block, DetectionReport, NodeStatus, SyncBeacon, decode

pytestmark = pytest.mark.firmware

NODE_ID = 3
RATE_PPM = 1500.0
EPOCH_MS = 1_234_567  # gateway time at the node's reset
SYNC_PERIOD_MS = 2000
NODE64 = 0x0013A20040000003
COORDINATOR64 = 0x0013A20040B0C0DE
# Gateway UART (the 0x10 beacon frame, ~44 bytes at 115200 baud) plus the radio hop: when
# the 0x90 frame starts reaching the node's UART after the gateway wrote the beacon.
BEACON_LINK_US = 44 * 87 + 2_000
SIM_MS = 12_000
STEP_MS = 250


def scene(gateway_ms: int, camera: str = "cmucam5") -> list[Block]:
    """What the camera sees: constant from K - 250 to K + 250 around each instant K. A Pixy2's
    picture is 316 x 208: its blocks reach x 315, y 207, width 316, height 208."""
    s = (gateway_ms + 250) // 500
    if camera == "pixy2":
        return [
            Block(1, 315 - (37 * s) % 296, 207 - (11 * s) % 190, 316 - s % 7, 208 - s % 5),
            Block(0o12, 10 + (13 * s) % 300, 200, 8, 9, angle=(s * 17) % 360 - 180),
        ][: 1 + s % 2]
    return [
        Block(1, 20 + (37 * s) % 280, 10 + (11 * s) % 180, 24, 30),
        Block(0o12, 300 - (13 * s) % 250, 150, 8, 9, angle=(s * 17) % 360 - 180),
    ][: 1 + s % 2]


@dataclass
class Sent:
    t_us: int
    frame: xbee.TransmitRequest

    @property
    def gateway_ms(self) -> float:
        return EPOCH_MS + self.t_us / 1000


@dataclass
class Run:
    camera: str
    sent: list[Sent]
    beacons: list[SyncBeacon]


@pytest.fixture(scope="module", params=["cmucam5", "pixy2"])
def run(request: pytest.FixtureRequest, harness: Path, firmware_elf: Path) -> Run:
    camera = request.param
    decoder = xbee.FrameDecoder(api_mode=2)
    out = Run(camera, [], [])
    timesync = TimeSync(TimesyncConfig(mode="fine", sync_period_ms=SYNC_PERIOD_MS))
    with FirmwareNode(
        firmware_elf, NODE_ID, rate_ppm=RATE_PPM, harness=harness, pixy=camera
    ) as node:
        node.deliver(50_000, xbee.encode_frame(xbee.ModemStatus(2), api_mode=2))
        for t_ms in range(0, SIM_MS, STEP_MS):
            # PIXY scene changes inside this step, in true (gateway) time.
            first = t_ms + (-(EPOCH_MS + t_ms + 250)) % 500
            for change in ([0] if t_ms == 0 else []) + list(range(first, t_ms + STEP_MS, 500)):
                node.set_pixy_frame(change * 1000, scene(EPOCH_MS + change, camera))
            # The first round would go out at t=0, before the node listens: start at 2 s.
            if t_ms >= SYNC_PERIOD_MS:
                now_s = (EPOCH_MS + t_ms) / 1000
                for req in timesync.due_beacons(now_s, [(NODE_ID, NODE64, 0x1003)]):
                    assert req.dest64 == NODE64
                    beacon = decode(req.data)
                    assert isinstance(beacon, SyncBeacon)
                    out.beacons.append(beacon)
                    rx = xbee.ReceivePacket(COORDINATOR64, 0x0000, 0x01, req.data)
                    node.deliver(t_ms * 1000 + BEACON_LINK_US, xbee.encode_frame(rx, api_mode=2))
            for t_us, data in node.advance_to((t_ms + STEP_MS) * 1000):
                for f in decoder.feed(data):
                    assert isinstance(f, xbee.TransmitRequest), f
                    out.sent.append(Sent(t_us, f))
    assert decoder.stats.discarded_bytes == 0
    return out


def test_every_frame_is_a_transmit_request_to_the_coordinator(run: Run) -> None:
    # A status, one report per second, less the report periods skipped when the first
    # beacon moves T from local to gateway time (a new epoch).
    assert len(run.sent) >= SIM_MS // 1000 - 2
    for s in run.sent:
        assert (s.frame.dest64, s.frame.dest16, s.frame.radius, s.frame.options) == (
            0,
            0xFFFE,
            0,
            0,
        )
    assert [s.frame.frame_id for s in run.sent] == list(range(1, len(run.sent) + 1))


def test_every_payload_decodes_and_status_comes_first(run: Run) -> None:
    messages = [decode(s.frame.data) for s in run.sent]
    assert isinstance(messages[0], NodeStatus)
    status = messages[0]
    pixy_type = {"cmucam5": L.PIXY_CMUCAM5, "pixy2": L.PIXY_PIXY2}[run.camera]
    assert (status.node_id, status.seq, status.fw_major, status.pixy_type) == (
        NODE_ID,
        0,
        1,
        pixy_type,
    )
    assert status.pixy_errors == 0 and status.pixy_frames > 0
    assert all(isinstance(m, DetectionReport) for m in messages[1:])
    reports = [m for m in messages if isinstance(m, DetectionReport)]
    assert [r.seq for r in reports] == list(range(len(reports)))
    assert reports[0].flags & L.DR_FLAG_FIRST and not any(
        r.flags & L.DR_FLAG_FIRST for r in reports[1:]
    )
    assert {r.node_id for r in reports} == {NODE_ID}


def _synced_reports(run: Run) -> list[tuple[Sent, DetectionReport]]:
    out = []
    for s in run.sent:
        m = decode(s.frame.data)
        # From the second beacon on, the node has a rate estimate (SPEC.md 5.2).
        if isinstance(m, DetectionReport) and m.beacon_seq >= 2:
            out.append((s, m))
    assert len(out) >= 6
    return out


def test_key_frames_sit_on_the_synchronised_instants(run: Run) -> None:
    for _, r in _synced_reports(run):
        assert r.flags & L.DR_FLAG_SYNCED and r.flags & L.DR_FLAG_FINE
        assert r.flags & L.DR_FLAG_KF0_VALID and r.flags & L.DR_FLAG_KF1_VALID
        k0, k1 = r.key_frames
        base = k0.time_ms - k0.time_ms % 1000
        for i, kf in enumerate(r.key_frames):
            instant = base + 500 * i
            assert instant <= kf.time_ms < instant + L.SAMPLE_TOLERANCE_MS
            if r.flags & (L.DR_FLAG_KF0_INTERP << i):
                assert kf.time_ms == instant
        assert k1.time_ms - k0.time_ms < 500 + L.SAMPLE_TOLERANCE_MS


def test_skew_estimate_matches_the_resonator(run: Run) -> None:
    # The node runs 1500 ppm fast, so it must slow its clock by 1500 / 1.0015 ppm. Receipt
    # times are whole millis() (which step by 1 or 2 ms): over beacon pairs 2 to 6 s apart
    # that leaves several hundred ppm of error in each estimate.
    want = -RATE_PPM / (1 + RATE_PPM * 1e-6)
    for _, r in _synced_reports(run):
        assert abs(r.skew_ppm - want) < 800, r.skew_ppm


def test_reports_leave_in_the_nodes_slot(run: Run) -> None:
    assert len(run.beacons) >= 5
    slots = {b.slot_for(NODE_ID) for b in run.beacons}
    assert len(slots) == 1
    (slot_ms,) = slots
    for s, r in _synced_reports(run):
        j = r.key_frames[0].time_ms // 1000
        slot_start = 1000 * (j + 1) + slot_ms
        # The first byte goes out on the first loop pass with T >= slot start; T is within a
        # few ms of gateway time in fine mode, and the slot is 100 ms long.
        assert slot_start - 5 <= s.gateway_ms < slot_start + 10, (s.gateway_ms, slot_start)


def test_blocks_reported_are_the_blocks_the_pixy_showed(run: Run) -> None:
    for _, r in _synced_reports(run):
        base = r.key_frames[0].time_ms - r.key_frames[0].time_ms % 1000
        for i, kf in enumerate(r.key_frames):
            want = scene(base + 500 * i, run.camera)
            assert list(kf.blocks) == want, (kf.time_ms, kf.blocks, want)
            assert kf.dropped == 0


def test_a_pixy2_that_boots_late_is_found_by_the_next_probe(
    harness: Path, firmware_elf: Path
) -> None:
    # A Pixy2 answers only "busy" for about a second after power-up; the node, powered at the
    # same time, keeps probing (every PixyClient::PROBE_PERIOD_MS) and then reads its blocks.
    # Its boot NodeStatus (at the 0x8A, 50 ms) honestly says no camera yet (pixy_type 0).
    boot_us = 1_200_000
    blocks = [Block(2, 300, 205, 40, 20)]
    decoder = xbee.FrameDecoder(api_mode=2)
    messages = []
    with FirmwareNode(
        firmware_elf, NODE_ID, harness=harness, pixy="pixy2", pixy2_boot_us=boot_us
    ) as node:
        node.deliver(50_000, xbee.encode_frame(xbee.ModemStatus(2), api_mode=2))
        node.set_pixy_frame(0, blocks)
        for _, data in node.advance_to(4_500_000):
            for f in decoder.feed(data):
                assert isinstance(f, xbee.TransmitRequest), f
                messages.append(decode(f.data))
    statuses = [m for m in messages if isinstance(m, NodeStatus)]
    reports = [m for m in messages if not isinstance(m, NodeStatus)]
    assert messages[0] == statuses[0] and statuses[0].pixy_type == L.PIXY_NONE
    # ... and as soon as the camera is found, a second NodeStatus says so (SPEC 5.3), not 60 s later
    assert [(s.seq, s.pixy_type) for s in statuses] == [(0, L.PIXY_NONE), (1, L.PIXY_PIXY2)]
    assert statuses[1].uptime_ms < boot_us // 1000 + 1500
    assert all(isinstance(r, DetectionReport) for r in reports) and len(reports) >= 3
    before, after = 0, 0
    for r in reports:
        assert isinstance(r, DetectionReport)
        for kf in r.valid_key_frames:
            # Unsynced: T is the node's millis(), i.e. simulated time here (no resonator error).
            if kf.time_ms < boot_us // 1000:
                assert kf.blocks == ()  # nothing read yet: valid with zero blocks (SPEC 5.3)
                before += 1
            elif kf.time_ms > boot_us // 1000 + 100:
                assert list(kf.blocks) == blocks
                after += 1
    assert before >= 1 and after >= 4, (before, after)
    last = reports[-1]
    assert isinstance(last, DetectionReport)
    assert last.flags & L.DR_FLAG_PIXY_OK
