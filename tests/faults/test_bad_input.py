"""Bad input on the radio side: each failure stays with its own report, is counted, and shows in
`Pipeline.counters()`; nothing that breaks SPEC.md's timing rules reaches the groups.

The first test runs the real gateway process on a pty; the others drive the core pipeline with
frames built by `protocol` (the core does no I/O, so its own behaviour needs no process).
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import pytest
from gateway_process import NODES, Coordinator, Gateway, report
from live_gateway import wait_for

from gateway.core.events import GroupClosed, PayloadRejected, SendFrame
from gateway.core.pipeline import Pipeline, PipelineConfig, valid_signature
from gateway.core.timesync import BeaconRecord, ClockFit, TimeSync, TimesyncConfig
from protocol import layout as L
from protocol.messages import Block, DetectionReport, KeyFrame, crc16, encode
from protocol.xbee import ReceivePacket, encode_frame

FLAGS = L.DR_FLAG_PIXY_OK | L.DR_FLAG_SYNCED | L.DR_FLAG_KF0_VALID | L.DR_FLAG_KF1_VALID


def _wrapped_report(node: int) -> ReceivePacket:
    """A report whose key frame 1 crosses 2^32 ms (key frame 0 at 2^32 - 256, 500 ms apart):
    what every node sends once per 49.7 days of gateway time."""
    good = encode(
        DetectionReport(
            node, 9, 1, 1000, FLAGS, (KeyFrame(0x10000000, ()), KeyFrame(0x100001F4, ()))
        )
    )
    at = good.index((0x10000000).to_bytes(4, "big"))
    body = good[:at] + (0xFFFFFF00).to_bytes(4, "big") + good[at + 4 : -2]
    return ReceivePacket(NODES[node], 0x1000 + node, 0x01, body + crc16(body).to_bytes(2, "big"))


def test_a_failing_report_never_takes_its_serial_chunk_neighbours(
    coordinator: Coordinator, tmp_path: Path
) -> None:
    gw = Gateway(coordinator, tmp_path)
    try:
        gw.start()
        damaged = report(1, 10, 1000)
        damaged = ReceivePacket(damaged.src64, damaged.src16, 0x01, damaged.data[:-1] + b"\x00")
        chunk = encode_frame(_wrapped_report(1), api_mode=2)  # raised ValueError before
        chunk += encode_frame(damaged, api_mode=2)  # a CRC that does not check
        for seq in range(1, 6):  # five good reports right behind them, in the same write
            chunk += encode_frame(report(2, seq, 1000 * seq), api_mode=2)
        os.write(coordinator.master, chunk)
        nodes = wait_for(
            lambda: (n := gw.get("/nodes")) and any(r["node"] == 2 for r in n) and n,
            "node 2's reports",
        )
        health = gw.get("/health")
    finally:
        assert gw.stop() == 0, gw.log_text()
    assert [r["reports"] for r in nodes if r["node"] == 2] == [5]
    # the wrapped report is one (SPEC.md's wrap rule), the damaged one is rejected and counted
    assert [r["reports"] for r in nodes if r["node"] == 1] == [1]
    assert health["service"]["payload_rejected"] == 1
    assert health["counters"]["pipeline"]["reports"] == 6  # every stage's counters in health
    assert "Traceback" not in gw.log_text()


def _rx(node: int, rep: DetectionReport) -> ReceivePacket:
    return ReceivePacket(NODES.get(node, 0x0013A200400000FF), 0x1000 + node, 0x01, encode(rep))


def _rep(node: int, seq: int, t0: int, t1: int | None = None, *, beacon_seq: int = 1,
         sig: int = 1) -> DetectionReport:  # fmt: skip
    blocks = (Block(sig, 100, 100, 10, 10),)
    t1 = t0 + 500 if t1 is None else t1
    return DetectionReport(
        node, seq, beacon_seq, 1000, FLAGS, (KeyFrame(t0, blocks), KeyFrame(t1, blocks))
    )


def _groups(events: Sequence[object]) -> list[GroupClosed]:
    return [e for e in events if isinstance(e, GroupClosed)]


def _coarse() -> Pipeline:
    return Pipeline(PipelineConfig(timesync=TimesyncConfig(mode="coarse")))


def test_any_exception_on_one_frame_is_contained_and_counted(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    real = TimeSync.estimate

    def failing(self: TimeSync, node_id: int, *args: object, **kw: object) -> object:
        if node_id == 7:
            raise ZeroDivisionError("a bug met by node 7's report")
        return real(self, node_id, *args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(TimeSync, "estimate", failing)
    p = _coarse()
    bad = p.feed_received(2.0, _rx(7, _rep(7, 1, 1000)))
    assert [type(e) for e in bad] == [PayloadRejected]
    assert isinstance(bad[0], PayloadRejected) and "ZeroDivisionError" in bad[0].error
    p.feed_received(2.0, _rx(1, _rep(1, 1, 1000)))
    out = p.feed_received(2.0, _rx(2, _rep(2, 1, 1003)))
    out += p.finish()
    assert {(g.group.index, tuple(v.node_id for v in g.group.views)) for g in _groups(out)} == {
        (2, (1, 2)),
        (3, (1, 2)),
    }
    c = p.counters()
    assert c["pipeline"]["frame_errors"] == 1 and c["pipeline"]["reports"] == 3


def test_key_frames_stamped_before_the_first_beacon_are_rejected() -> None:
    p = _coarse()
    out = p.feed_received(2.0, _rx(1, _rep(1, 1, 1000, beacon_seq=0)))
    out += p.feed_received(2.0, _rx(2, _rep(2, 1, 1003, beacon_seq=0)))
    out += p.finish()
    assert not _groups(out)
    assert p.counters()["pipeline"]["reports_before_first_beacon"] == 2


@pytest.mark.parametrize(
    ("t0", "t1"),
    [
        (1003, 1513),  # key frame 1 of period 1 claimed for period 1's 500 ms instant + 13: fine
        (3, 1513),  # key frame 1 claimed in the next period
        (1030, 1530),  # 30 ms after its instants: beyond SAMPLE_TOLERANCE_MS
        (1500, 2000),  # key frame 0 at a key frame 1 instant
    ],
)
def test_key_frames_outside_their_instants_are_rejected(t0: int, t1: int) -> None:
    p = _coarse()
    out = p.feed_received(2.0, _rx(1, _rep(1, 1, t0, t1))) + p.finish()
    ok = (t0, t1) == (1003, 1513)
    assert bool(_groups(out)) is ok
    assert p.counters()["pipeline"]["reports_bad_timing"] == (0 if ok else 1)


def test_phantom_signatures_create_no_robot() -> None:
    assert [s for s in (1, 7, 0o12, 0o1234, 0o12345) if valid_signature(s)] == [
        1,
        7,
        0o12,
        0o1234,
        0o12345,
    ]
    assert not any(valid_signature(s) for s in (0, 8, 0o11, 0o77777, 0xFFFF, 0o123456))
    p = _coarse()
    out: list[object] = []
    for seq, sig in enumerate((0x7FFF, 0xFFFF, 1), start=1):
        out += p.feed_received(2.0, _rx(1, _rep(1, seq, 1000 * seq, sig=sig)))
    out += p.finish()
    assert {g.group.signature for g in _groups(out)} == {1}
    assert p.counters()["pipeline"]["blocks_bad_signature"] == 4  # 2 key frames x 2 phantoms


def test_a_silent_node_is_forgotten_and_beacons_stop() -> None:
    p = Pipeline(PipelineConfig(node_expiry_s=60.0))
    p.feed_received(1.0, _rx(200, _rep(200, 1, 0)))  # an id no real node has
    assert 200 in p.registry.nodes
    p.tick(30.0)
    assert 200 in p.registry.nodes
    p.tick(62.0)
    assert 200 not in p.registry.nodes and p.counters()["pipeline"]["nodes_expired"] == 1
    later = p.tick(100.0) + p.tick(200.0)
    assert not [e for e in later if isinstance(e, SendFrame)]  # no beacon for it any more


def test_every_counter_is_in_one_snapshot() -> None:
    p = Pipeline(PipelineConfig(cameras=None))
    c = p.counters()
    for stage, names in {
        "pipeline": ("reports", "payload_errors", "frame_errors", "reports_bad_timing",
                     "reports_before_first_beacon", "blocks_bad_signature", "nodes_expired"),
        "clustering": ("too_late", "out_of_window", "late", "duplicates", "duplicate_views"),
        "timesync": ("unknown_beacons", "stale_mappings", "rejected_slopes"),
        "registry": ("payload_errors", "nodes"),
    }.items():  # fmt: skip
        assert all(isinstance(c[stage][n], int) for n in names), (stage, c[stage])


def test_a_first_period_rate_beyond_the_skew_limit_is_not_used() -> None:
    ts = TimeSync(TimesyncConfig(mode="fine"))
    ns = ts._node(1)
    fit = ClockFit(0.0, 0.0, 1.0, 1, 0.5, 0.0, 0)

    def envelope(rate: float) -> float | None:
        # uplink points of a clock running `rate` against the fit: (local ms, gateway ms)
        ns.uplink = deque([(lo, lo * rate + 5.0) for lo in (500.0, 1500.0, 2500.0, 3500.0)])
        return ts._first_period_slope(ns, fit)

    near = envelope(1.0 + 150e-6)  # a 150 ppm crystal
    assert near is not None and math.isclose(near, 1.0 + 150e-6, rel_tol=0, abs_tol=2e-6)
    assert envelope(1.3) is None  # what one report claimed 1 s off its instant gives
    assert ts.stats.rejected_slopes == 1


def test_the_usb_latency_timer_is_taken_off_the_radio_estimate() -> None:
    rec = BeaconRecord(
        node_id=1, beacon_seq=1, gateway_time_ms=0, latency_us=0, flags=0, sent_ms=0.0,
        uart_tx_ms=1.5, uart_node_ms=1.5, frame_id=1, rtt_ms=20.0, delivered=True,
    )  # fmt: skip
    plain = TimeSync(TimesyncConfig()).latency_estimate_ms(rec)
    ftdi = TimeSync(TimesyncConfig(usb_latency_timer_ms=16.0)).latency_estimate_ms(rec)
    assert plain - ftdi == pytest.approx(8.0)  # the mean read delay of a 16 ms timer
