"""The emulator's node names, in each report, the beacon whose receipt time it carries.

SPEC.md 5.3: "The report names the beacon in effect when its later key frame was sampled";
beacon_seq, beacon_local_ms and skew_ppm must all describe that one beacon, or the gateway
pairs one beacon's send time with another's receipt time. The firmware (node.cpp: sample()
and send_report()) copies all three from the pending report; the emulator's model must too.
"""

from __future__ import annotations

import random

from gateway.emulator.clock import NodeClock
from gateway.emulator.node import CameraNode, NodeConfig
from gateway.emulator.sim import Sim
from protocol import layout as L
from protocol.messages import DetectionReport, SyncBeacon, decode, encode

NODE_ID = 5  # derived slot: ((5 - 1) mod 10) * 100 = 400 ms into the next report period
FINE = L.SB_FLAG_FINE | L.SB_FLAG_LATENCY


def _run_node(
    beacons: list[tuple[int, SyncBeacon]], until_us: int
) -> tuple[CameraNode, list[DetectionReport]]:
    sim = Sim()
    sent: list[tuple[int, bytes]] = []

    def transmit(node: CameraNode, rf: bytes) -> int:
        sent.append((sim.now_us, rf))
        return sim.now_us + 1000

    clock = NodeClock(boot_us=300_000, rate_ppm=1500.0, jitter_us=0)
    cfg = NodeConfig(NODE_ID, 0x0013A200400000A5, 0x1005, None, clock, 100_000, 0)
    node = CameraNode(sim, cfg, [], random.Random(1), transmit, lambda rec: None)
    node.boot()
    for t_us, b in beacons:
        sim.at(t_us, node.beacon_parsed, encode(b))
    sim.run_until(until_us)
    reports = [m for _, rf in sent if isinstance(m := decode(rf), DetectionReport)]
    return node, reports


def test_report_sent_after_a_newer_beacon_still_names_the_beacon_it_was_sampled_under() -> None:
    # Beacon 1 at 2.0 s; beacon 2 at 3.7 s, after key frame 3500 of report period 3 was
    # sampled (an empty frame is sampled 22 ms after K) and before that report is due
    # (T >= 4000 + 400). Receipt times are exact: no loop jitter.
    b1 = SyncBeacon(1, 2000, node_id=NODE_ID, flags=FINE, latency_us=0)
    b2 = SyncBeacon(2, 3700, node_id=NODE_ID, flags=FINE, latency_us=0)
    node, reports = _run_node([(2_000_000, b1), (3_700_000, b2)], 6_000_000)
    clock = node.cfg.clock
    l1, l2 = clock.millis(2_000_000), clock.millis(3_700_000)
    by_period = {r.key_frames[0].time_ms // 1000: r for r in reports}
    r3, r4 = by_period[3], by_period[4]
    assert r3.flags & L.DR_FLAG_KF1_VALID
    assert (r3.beacon_seq, r3.beacon_local_ms) == (1, l1)
    # the rate of one pair is still unknown: the skew the report names is beacon 1's (0)
    assert r3.skew_ppm == 0
    assert (r4.beacon_seq, r4.beacon_local_ms) == (2, l2)
    # beacon 2 made the second pair: its skew is the fitted one (SPEC.md 5.2 step 4)
    assert r4.skew_ppm == node.clock.skew_ppm != 0


def test_every_report_pairs_a_beacon_with_one_receipt_time_only() -> None:
    # Beacons every 0.7 s land at every phase of the report schedule.
    beacons = [
        (2_000_000 + 700_000 * i, SyncBeacon(i + 1, 2000 + 700 * i, node_id=NODE_ID, flags=FINE))
        for i in range(12)
    ]
    node, reports = _run_node(beacons, 11_000_000)
    receipts = {i + 1: node.cfg.clock.millis(t) for i, (t, _) in enumerate(beacons)}
    named = [r for r in reports if r.beacon_seq]
    assert len(named) >= 8
    for r in named:
        assert r.beacon_local_ms == receipts[r.beacon_seq], r
