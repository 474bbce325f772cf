"""A node that joins twice in one sync round gets two beacons that a report can tell apart.

Found on the live demo (seed 3): a node's boot NodeStatus made the gateway beacon it, its first
report (FIRST flag, seq 0) made it beacon it again, and both beacons carried the round's sequence
number. The node reported its receipt of the first; the gateway paired it with the second's send
time, and every key frame of that node was off by the time between the two (1.16 s).
"""

from __future__ import annotations

import pytest

from gateway.core.pipeline import Pipeline, PipelineConfig
from protocol import layout as L
from protocol.messages import (
    Block,
    DetectionReport,
    KeyFrame,
    NodeStatus,
    SyncBeacon,
    decode,
    encode,
)
from protocol.xbee import ReceivePacket, TransmitRequest

SRC64, SRC16 = 0x0013A20000000001, 0x1001


def _rx(msg: object) -> ReceivePacket:
    return ReceivePacket(SRC64, SRC16, 0x01, encode(msg))  # type: ignore[arg-type]


def _beacons(events: list[object]) -> list[tuple[TransmitRequest, SyncBeacon]]:
    out = []
    for ev in events:
        frame = getattr(ev, "frame", None)
        if isinstance(frame, TransmitRequest):
            b = decode(frame.data)
            assert isinstance(b, SyncBeacon)
            out.append((frame, b))
    return out


@pytest.mark.parametrize("mode", ["coarse", "fine"])
def test_two_join_beacons_in_one_round_have_different_numbers(mode: str) -> None:
    p = Pipeline(PipelineConfig.for_mode(mode))  # type: ignore[arg-type]
    boot = NodeStatus(1, 0, L.DR_FLAG_PIXY_OK, 1, 0, 800, 900, L.PIXY_CMUCAM5, 0)
    first = _beacons(p.feed_received(0.815, _rx(boot)))
    ((f1, b1),) = first
    p.feed_sent(0.815, f1)
    # The node set its clock on b1 at local 235 ms (receipt 0.830 s gateway time); its first
    # report comes a second later and names b1.
    kf = (
        KeyFrame(1000, (Block(1, 100, 80, 10, 12),)),
        KeyFrame(1500, (Block(1, 104, 80, 10, 12),)),
    )
    flags = (
        L.DR_FLAG_PIXY_OK
        | L.DR_FLAG_SYNCED
        | L.DR_FLAG_KF0_VALID
        | L.DR_FLAG_KF1_VALID
        | L.DR_FLAG_FIRST
    )
    report = DetectionReport(1, 0, b1.beacon_seq, 235, flags, kf)
    events = p.feed_received(2.03, _rx(report))
    for f2, b2 in _beacons(events):
        p.feed_sent(2.035, f2)
        assert b2.beacon_seq != b1.beacon_seq
    # whatever the gateway sent since, the report's key frames are where the node put them
    if mode == "fine":
        est = p.timesync.estimate(1, 1000, 2030)
        assert abs(est.t_est_ms - 1000) < 30  # not 1000 - (2030 - 815)
