"""The real firmware ELF in simavr: when the SYNCED flag of a report is evaluated (SPEC.md 5.3).

One node (CMUcam5, resonator 1500 ppm fast) gets coarse beacons at 2 s and 4 s, then none
until 12.1 s: it is synced until its last beacon is SYNC_LOST_BEACONS sync periods old (10 s),
then not. The report whose key frames were both sampled in that gap leaves just after the
beacon of 12.1 s; SYNCED belongs to the key frames, so that report must not carry it, while
the reports sampled before the gap and after the new beacon do.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from gateway.emulator.firmware_node import FirmwareNode
from protocol import layout as L
from protocol import xbee
from protocol.messages import Block, DetectionReport, SyncBeacon, decode, encode

pytestmark = pytest.mark.firmware

NODE_ID = 3
EPOCH_MS = 1_000_000  # gateway time at the node's reset
SYNC_PERIOD_MS = 2000
BEACONS_MS = (2000, 4000, 12_100)  # true time of each beacon; none from 4 s to 12.1 s
SIM_MS = 15_000
LINK_US = 44 * 87 + 2_000


def test_synced_is_the_key_frames_not_the_send_times(harness: Path, firmware_elf: Path) -> None:
    decoder = xbee.FrameDecoder(api_mode=2)
    sent: list[tuple[int, DetectionReport]] = []
    with FirmwareNode(firmware_elf, NODE_ID, rate_ppm=1500.0, harness=harness) as node:
        node.deliver(50_000, xbee.encode_frame(xbee.ModemStatus(2), api_mode=2))
        node.set_pixy_frame(0, [Block(1, 100, 100, 20, 20)])
        for seq, t_ms in enumerate(BEACONS_MS, start=1):
            beacon = SyncBeacon(
                seq, EPOCH_MS + t_ms, node_id=NODE_ID, sync_period_ms=SYNC_PERIOD_MS
            )
            rx = xbee.ReceivePacket(0x0013A20040B0C0DE, 0, 0x01, encode(beacon))
            node.deliver(t_ms * 1000 + LINK_US, xbee.encode_frame(rx, api_mode=2))
        for t_us, data in node.advance_to(SIM_MS * 1000):
            for frame in decoder.feed(data):
                assert isinstance(frame, xbee.TransmitRequest)
                message = decode(frame.data)
                if isinstance(message, DetectionReport):
                    sent.append((t_us, message))
    lost_ms = EPOCH_MS + BEACONS_MS[1] + L.SYNC_LOST_BEACONS * SYNC_PERIOD_MS
    resumed_ms = EPOCH_MS + BEACONS_MS[2]
    both = L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID
    in_gap = [
        r
        for t_us, r in sent
        if r.flags & both == both
        and all(lost_ms + 20 < kf.time_ms < resumed_ms for kf in r.key_frames)
    ]
    after_resume = [(t, r) for t, r in sent if t > BEACONS_MS[2] * 1000 + LINK_US]
    assert in_gap, [(t, r.key_frames[0].time_ms) for t, r in sent]
    # The report sampled in the gap that leaves after the new beacon: SYNCED clear.
    straddling = [r for t, r in after_resume if r in in_gap]
    assert straddling, "no report sampled in the gap left after the new beacon"
    assert not any(r.flags & L.DR_FLAG_SYNCED for r in in_gap)
    # Reports sampled while synced carry it, before the gap and after the new beacon.
    first_ms = EPOCH_MS + BEACONS_MS[0]
    before = [
        r
        for _, r in sent
        if r.flags & both == both
        and all(first_ms + 20 < kf.time_ms < lost_ms - 20 for kf in r.key_frames)
    ]
    later = [
        r for _, r in sent if r.flags & both == both and r.key_frames[0].time_ms > resumed_ms + 20
    ]
    assert before and later
    assert all(r.flags & L.DR_FLAG_SYNCED for r in before + later), [
        (r.key_frames[0].time_ms, r.flags) for r in before + later
    ]
