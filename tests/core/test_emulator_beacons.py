"""The emulator's stand-in gateway (`emulate --fast`): its beacon rounds, and what they do.

Fine mode sends one broadcast per round (a single MAC transmission that every node of the hop
hears at the same instant), coarse mode the paper's unicast per node; the runs below check,
against the emulator's truth, that nodes synchronised by broadcasts sample their key-frame
instants within a few milliseconds of each other, and that the gateway, replaying the
capture, estimates those instants within a millisecond.
"""

from __future__ import annotations

import io
import json
import statistics
from pathlib import Path

from gateway.core.events import GroupClosed
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.emulator.beacons import BeaconSender
from gateway.emulator.coordinator import PROCESS_US, byte_time_us
from gateway.emulator.fast import run_fast
from gateway.emulator.radio import airtime_us
from gateway.emulator.scenarios import scenario
from gateway.io.capture import CaptureWriter, read_capture
from protocol import layout as L
from protocol import xbee as X
from protocol.messages import SyncBeacon, decode, encode


def _sender(sync: str) -> BeaconSender:
    s = BeaconSender(scenario("paper-room1", sync=sync), 2, 115200)
    for node_id in (2, 1):  # learnt from their joins (0x95, NI "CAMn")
        a64, a16 = 0x0013A20040A00000 + node_id, 0x1000 + node_id
        join = X.NodeIdentification(
            a64, a16, 0x02, a16, a64, f"CAM{node_id}", 0xFFFE, 1, 2, 0xC105, 0x101E
        )
        s.observe(X.encode_frame(join, 2))
    return s


def _beacons(writes: list[tuple[int, bytes]]) -> list[tuple[int, X.TransmitRequest, SyncBeacon]]:
    out = []
    for t, wire in writes:
        (frame,) = X.FrameDecoder(2).feed(wire)
        assert isinstance(frame, X.TransmitRequest)
        b = decode(frame.data)
        assert isinstance(b, SyncBeacon)
        out.append((t, frame, b))
    return out


def test_fine_rounds_are_one_broadcast_with_latency() -> None:
    s = _sender("fine")
    ((t, frame, b),) = _beacons(s.round(1_500_000))
    assert (t, frame.dest64, b.node_id) == (1_500_000, X.BROADCAST64, L.SB_NODE_BROADCAST)
    assert b.flags == L.SB_FLAG_FINE | L.SB_FLAG_LATENCY
    assert (b.beacon_seq, b.gateway_time_ms, b.slot_offset_ms) == (1, 1500, L.SB_SLOT_DERIVE)
    # UART of the 0x10 + XBee turnaround + airtime + UART of the 0x90 at the node, no hop
    # latency: a broadcast is not acknowledged, so nothing waits for an ACK or a retry
    wire = X.encode_frame(frame, 2)
    node_uart = byte_time_us(len(encode(b)) + 16, 115200)  # 0x90 framing: 16 bytes
    expected = byte_time_us(len(wire), 115200) + PROCESS_US + airtime_us(24) + node_uart
    assert b.latency_us == expected
    assert s.next_round_us == 6_500_000
    assert len(encode(b)) == 24


def test_coarse_rounds_are_one_unicast_per_node_in_node_order() -> None:
    s = _sender("coarse")
    got = _beacons(s.round(1_500_000))
    assert [(f.dest64 & 0xFF, b.node_id, b.flags, b.beacon_seq) for _, f, b in got] == [
        (1, 1, 0, 1),
        (2, 2, 0, 1),
    ]
    assert got[1][0] > got[0][0]  # the second is written once the first left the UART


def test_broadcast_beacons_keep_the_nodes_sampling_instants_within_milliseconds() -> None:
    truth = io.StringIO()
    run_fast(scenario("paper-room1", sync="fine"), 1, 40.0, truth=truth)
    by_index: dict[int, list[float]] = {}
    for line in truth.getvalue().splitlines():
        r = json.loads(line)
        interpolated = r.get("type") == "keyframe" and round(r["t_claimed"] * 1000) % 500 == 0
        if interpolated and r["t_claimed"] >= 20.0:  # after two sync periods
            by_index.setdefault(r["index"], []).append(r["t_true"])
    spreads = [(max(ts) - min(ts)) * 1000.0 for ts in by_index.values() if len(ts) >= 2]
    assert len(spreads) >= 30
    assert statistics.fmean(spreads) <= 2.5, spreads


def test_gateway_estimates_broadcast_synced_instants_within_a_millisecond_on_average(
    tmp_path: Path,
) -> None:
    cap_path = tmp_path / "fine.wcap"
    truth = io.StringIO()
    with CaptureWriter(cap_path, {"source": "emulator"}) as cap:
        run_fast(scenario("paper-room1", sync="fine"), 2, 60.0, capture=cap, truth=truth)
    true_s = {
        (r["node"], r["index"]): r["t_true"]
        for r in map(json.loads, truth.getvalue().splitlines())
        if r["type"] == "keyframe"
    }
    p = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    rx, tx = X.FrameDecoder(2), X.FrameDecoder(2)
    events = []
    for rec in read_capture(cap_path).records:
        t = rec.mono_ns / 1e9
        events += p.tick(t)
        if rec.direction == "rx":
            for f in rx.feed(rec.data):
                events += p.feed_received(t, f)
        else:
            for f in tx.feed(rec.data):
                events += p.feed_sent(t, f)
    events += p.finish()
    errors = [
        abs(v.t_est - true_s[(v.node_id, v.index)]) * 1000.0
        for e in events
        # from the fourth sync period on, when the clock models have their first four pairs
        if isinstance(e, GroupClosed) and e.group.instant >= 20.0
        for v in e.group.views
    ]
    assert len(errors) >= 100
    assert statistics.fmean(errors) <= 1.0
    assert max(errors) <= 5.0
