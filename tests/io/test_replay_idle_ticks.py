"""The capture feeder skips the timer's ticks that `Pipeline.idle_until` says would change
nothing but the clustering watermark (gateway/io/replay.py). On random traffic (fixed seeds:
lost, duplicated and reordered reports, every node silent for a while so the node set empties
and settles again, node expiry, records out of time order) it must give the same events, in
the same order, and leave the pipeline in the same state, as a feeder that runs every tick."""

from __future__ import annotations

import dataclasses
import math
import random

import pytest
from core.traffic import make_traffic

from gateway.core.clustering import ClusterConfig
from gateway.core.pipeline import Pipeline, PipelineConfig
from gateway.io.capture import CaptureRecord
from gateway.io.replay import CaptureFeeder
from protocol import layout as L
from protocol.messages import DetectionReport, decode, encode
from protocol.xbee import ReceivePacket, encode_frame


class _EveryTick(Pipeline):
    """A pipeline whose ticks are never idle: the feeder runs each of them in full."""

    def idle_until(self) -> float:
        return -math.inf


def _records(seed: int) -> list[CaptureRecord]:
    rng = random.Random(seed)
    tr = make_traffic(
        n_nodes=rng.choice((2, 4, 5)),
        duration_s=90.0,
        loss=rng.choice((0.0, 0.1, 0.3)),
        dup=rng.choice((0.0, 0.05)),
        reorder_ms=rng.choice((0.0, 400.0)),
        seed=seed,
    )
    items = tr.items
    t0 = items[0][0]
    # every node silent for a while (the node set empties, then settles again), one node
    # silent for longer (it is forgotten), and some reports not SYNCED (the node leaves the set)
    hush = (t0 + rng.uniform(20, 40), rng.uniform(2, 8))
    quiet = 0x0013A20040000000 + 1
    out = []
    for t, direction, frame in items:
        if hush[0] <= t < hush[0] + hush[1]:
            continue
        if 50 + t0 <= t < 75 + t0 and getattr(frame, "src64", None) == quiet:
            continue
        if isinstance(frame, ReceivePacket) and rng.random() < 0.03:
            msg = decode(frame.data)
            if isinstance(msg, DetectionReport):
                msg = dataclasses.replace(msg, flags=msg.flags & ~L.DR_FLAG_SYNCED)
                frame = dataclasses.replace(frame, data=encode(msg))
        ns = round(t * 1e9)
        if rng.random() < 0.01:
            ns -= rng.randrange(1, 300_000_000)  # a record out of time order
        out.append(CaptureRecord(direction, ns, ns, encode_frame(frame, 2)))  # type: ignore[arg-type]
    return out


def _state(p: Pipeline) -> tuple[object, ...]:
    c = p.clusterer
    return (
        c.watermark_ms,
        c.next_close_ms(),
        c.has_expected,
        sorted(c._closed.items()),
        sorted((i, b.views, b.reported) for i, b in c._open.items()),
        dataclasses.astuple(c.stats),
        p.counters(),
        p._next_expiry,  # when the next tick looks for silent nodes
        sorted(p.registry.nodes),
    )


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("provisional", [False, True])
def test_skipped_ticks_change_nothing(seed: int, provisional: bool) -> None:
    records = _records(seed)
    config = PipelineConfig(
        timesync=PipelineConfig.for_mode("fine").timesync,
        cluster=ClusterConfig(provisional=provisional),
        generate_beacons=False,
        active_within_s=random.Random(seed).choice((0.8, 1.2, 3.0)),
        node_expiry_s=20.0,
    )
    fast, full = Pipeline(config), _EveryTick(config)
    a, b = CaptureFeeder(fast, 2), CaptureFeeder(full, 2)
    events = 0
    for rec in records:
        got, want = a.feed(rec), b.feed(rec)
        assert got == want
        assert _state(fast) == _state(full)
        events += len(got)
    assert fast.finish() == full.finish()
    assert events > 100
    assert fast.stats.nodes_expired > 0
    assert fast.stats.unsynced_reports > 0
