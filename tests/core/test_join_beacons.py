"""A node that joins twice in one sync round gets two beacons that a report can tell apart.

Found on the live demo (seed 3): a node's boot NodeStatus made the gateway beacon it, its first
report (FIRST flag, seq 0) made it beacon it again, and both beacons carried the round's sequence
number. The node reported its receipt of the first; the gateway paired it with the second's send
time, and every key frame of that node was off by the time between the two (1.16 s).
"""

from __future__ import annotations

from collections.abc import Sequence

import pytest

from gateway.core.events import NodeJoined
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


def _beacons(events: Sequence[object]) -> list[tuple[TransmitRequest, SyncBeacon]]:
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


def _status(seq: int, uptime_ms: int) -> NodeStatus:
    return NodeStatus(1, seq, L.DR_FLAG_PIXY_OK, 1, 0, uptime_ms, 900, L.PIXY_CMUCAM5, 0)


def _first_report(beacon_seq: int, x: int) -> DetectionReport:
    kf = (KeyFrame(1000, (Block(1, x, 80, 10, 12),)), KeyFrame(1500, ()))
    flags = L.DR_FLAG_PIXY_OK | L.DR_FLAG_SYNCED | L.DR_FLAG_KF0_VALID | L.DR_FLAG_FIRST
    return DetectionReport(1, 0, beacon_seq, 235, flags, kf)


def test_boot_status_then_first_report_is_one_start_and_a_later_boot_is_a_reboot() -> None:
    p = Pipeline(PipelineConfig.for_mode("fine"))
    joins = []
    for t, msg in [
        (0.8, _status(0, 800)),
        (1.0, _first_report(1, 100)),
        (1.01, _first_report(1, 100)),  # a MAC-retry duplicate of it
        (5.0, _status(0, 800)),  # a duplicate of the boot status, not a reboot
        (9.0, _status(0, 700)),  # the node restarted
        (10.0, _first_report(3, 140)),  # ... and this first report belongs to that restart
    ]:
        joins += [ev for ev in p.feed_received(t, _rx(msg)) if isinstance(ev, NodeJoined)]
    assert [(ev.time, ev.rebooted) for ev in joins] == [(0.8, False), (9.0, True)]
    assert p.registry.nodes[1].reboots == 1


def test_a_first_report_after_reports_without_a_status_is_a_reboot() -> None:
    p = Pipeline(PipelineConfig.for_mode("coarse"))
    p.feed_received(1.0, _rx(_first_report(1, 100)))
    p.feed_received(
        2.0,
        _rx(
            DetectionReport(
                1, 1, 1, 235, L.DR_FLAG_SYNCED, (KeyFrame(2000, ()), KeyFrame(2500, ()))
            )
        ),
    )
    events = p.feed_received(3.0, _rx(_first_report(1, 120)))
    assert any(getattr(ev, "rebooted", False) for ev in events)
    assert p.registry.nodes[1].reboots == 1
