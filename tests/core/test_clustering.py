"""Streaming clustering: completeness, watermark, duplicates, late revisions, bounded memory."""

from __future__ import annotations

import pytest

from gateway.core.clustering import ClusterConfig, Clusterer
from gateway.core.events import GroupClosed, View
from gateway.core.pipeline import Pipeline, PipelineConfig
from protocol.messages import Block

from .traffic import feed, make_traffic


def view(node: int, index: int, claimed_ms: int, sig: int = 1) -> View:
    t = claimed_ms / 1000.0
    b = Block(sig, 10, 10, 5, 5)
    return View(node, sig, index, 0, t, t, 0.001, False, (b,), t)


def _history(c: Clusterer, nodes: dict[int, int], sig: int = 1) -> None:
    """Each node saw `sig` at index 16 and 17 and reported period 8 `nodes[n]` ms after its end
    (those groups close as the history is fed)."""
    c.set_expected(frozenset(nodes))
    for n, offset in nodes.items():
        c.add(n, [view(n, 16, 8_002, sig), view(n, 17, 8_502, sig)], [16, 17], 9_000 + offset)


def test_group_closes_when_every_node_that_saw_the_robot_reported() -> None:
    c = Clusterer()
    _history(c, {1: 100, 2: 200})
    c.set_expected(frozenset({1, 2}))
    assert c.add(1, [view(1, 20, 10_003)], [20, 21], 11_100) == []
    (g,) = c.add(2, [view(2, 20, 10_011)], [20, 21], 11_200)
    assert (g.index, g.nodes, g.reason, g.late) == (20, (1, 2), "complete", False)
    assert g.t_u_ms == 8.0


def test_a_node_that_has_not_seen_the_robot_is_not_waited_for() -> None:
    c = Clusterer()
    _history(c, {1: 100, 2: 200})
    _history(c, {3: 300}, sig=2)  # node 3 sees another robot only
    c.set_expected(frozenset({1, 2, 3}))
    before = c.stats.closed_complete
    c.add(1, [view(1, 20, 10_003)], [20, 21], 11_100)
    (g,) = c.add(2, [view(2, 20, 10_011)], [20, 21], 11_200)
    assert (g.nodes, g.reason) == ((1, 2), "complete")
    assert c.stats.closed_complete == before + 1


def test_a_lost_report_is_given_up_after_its_slot_not_at_the_watermark() -> None:
    # Node 2 reports 200 ms after each period ends; with the 150 ms margin its report for
    # period 10 (indices 20, 21) is given up at 11_350, not at the watermark's 12_500.
    c = Clusterer(ClusterConfig(arrival_margin_ms=150))
    _history(c, {1: 100, 2: 200})
    c.set_expected(frozenset({1, 2}))
    c.add(1, [view(1, 20, 10_003)], [20, 21], 11_100)
    assert c.advance(11_349) == []
    (g,) = c.advance(11_350)
    assert (g.nodes, g.reason) == ((1,), "schedule")
    assert c.expected_arrival_ms(2, 20) == 11_350
    # the report, when it does come, revises the group
    (late,) = c.add(2, [view(2, 20, 10_011)], [20, 21], 11_600)
    assert (late.nodes, late.revision, late.reason) == ((1, 2), 1, "late")


def test_watermark_closes_a_group_missing_a_node_with_no_arrival_history() -> None:
    c = Clusterer(ClusterConfig(allowed_delay_ms=500))
    c.add(2, [view(2, 17, 8_502)], [], 9_200)  # seen, but no report period: no arrival yet
    c.set_expected(frozenset({1, 2}))
    c.add(1, [view(1, 20, 10_003)], [20, 21], 11_100)
    assert c.advance(12_499) == []
    (g,) = c.advance(12_500)  # end of the next report period + 500 ms
    assert (g.nodes, g.reason) == ((1,), "watermark")


def test_until_the_node_set_settles_only_the_watermark_closes() -> None:
    c = Clusterer(ClusterConfig(allowed_delay_ms=500))
    _history(c, {1: 100})
    c.set_expected(frozenset())  # what the pipeline says before the node set settles
    c.add(1, [view(1, 20, 10_003)], [20, 21], 11_100)
    assert c.advance(12_499) == []
    (g,) = c.advance(12_500)
    assert g.reason == "watermark"


def test_late_key_frame_revises_the_closed_group_and_duplicates_are_dropped() -> None:
    c = Clusterer()
    c.add(1, [view(1, 20, 10_003)], [20, 21], 11_100)
    c.advance(13_000)
    (g,) = c.add(2, [view(2, 20, 10_009)], [20, 21], 13_100)
    assert (g.nodes, g.late, g.revision, g.reason) == ((1, 2), True, 1, "late")
    assert c.add(2, [view(2, 20, 10_009)], [20, 21], 13_200) == []
    assert c.stats.late == 2 and c.stats.duplicate_views == 1
    assert c.is_duplicate(1, 7, 0xBEEF) is False and c.is_duplicate(1, 7, 0xBEEF) is True


def test_far_future_and_too_old_key_frames_are_dropped() -> None:
    c = Clusterer(ClusterConfig(horizon_ms=5000, retention_ms=10_000))
    assert c.add(1, [view(1, 200, 100_000)], [200, 201], 50_000) == []
    assert c.stats.out_of_window == 1
    assert c.add(1, [view(1, 2, 1_000)], [2, 3], 50_000) == []
    assert c.stats.too_late == 1


@pytest.mark.slow
def test_an_hour_of_lossy_duplicated_reordered_traffic_keeps_groups_clean_and_memory_flat() -> None:
    tr = make_traffic(
        n_nodes=4, duration_s=3600.0, fine=False, loss=0.10, dup=0.02, reorder_ms=600.0, seed=7
    )
    p = Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False))
    peak: dict[str, int] = {}
    peak_first_10_min: dict[str, int] = {}
    groups = 0
    t_start = tr.items[0][0]
    for t, direction, frame in tr.items:
        evs = p.tick(t)
        evs += p.feed_received(t, frame) if direction == "rx" else p.feed_sent(t, frame)  # type: ignore[arg-type]
        for e in evs:
            if isinstance(e, GroupClosed):
                groups += 1
                g = e.group
                assert len(set(g.nodes)) == len(g.nodes)  # no duplicate in a group
                for v in g.views:
                    assert v.index == g.index  # no group mixes instants
                    assert round(tr.truth[(v.node_id, v.index)] * 2) == g.index  # truly that K
                    assert tr.claimed[(v.node_id, v.index)] // 500 == g.index
        sizes = p.sizes()
        target = peak_first_10_min if t - t_start < 600 else peak
        for k, n in sizes.items():
            target[k] = max(target.get(k, 0), n)
    assert groups > 6000
    assert p.clusterer.stats.duplicates > 100
    assert peak["timesync.beacons"] <= p.config.timesync.beacons_kept  # a fixed-size window
    for k, n in peak.items():
        if k.startswith("cluster."):  # the clusterer's structures stay flat after 10 minutes
            assert n <= peak_first_10_min[k] * 1.25 + 8, (k, n, peak_first_10_min[k])


def test_feed_is_deterministic() -> None:
    tr = make_traffic(duration_s=20.0, loss=0.1, dup=0.05, reorder_ms=300.0, seed=3)
    runs = [
        [e for e in feed(Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False)), tr)]
        for _ in range(2)
    ]
    assert runs[0] == runs[1]


def _stalled_history(config: ClusterConfig) -> Clusterer:
    """Node 2 reports 200 ms after each period's end, once 900 ms (a stall of the link)."""
    c = Clusterer(config)
    c.set_expected(frozenset({1, 2}))
    for j in range(8, 24):
        for n, offset in ((1, 100), (2, 900 if j == 10 else 200)):
            kfs = [view(n, 2 * j, j * 1000 + 2), view(n, 2 * j + 1, j * 1000 + 502)]
            c.add(n, kfs, [2 * j, 2 * j + 1], (j + 1) * 1000 + offset)
    return c


def test_one_stalled_report_does_not_set_the_wait_for_the_next_ones() -> None:
    c = _stalled_history(ClusterConfig())
    assert c.expected_arrival_ms(2, 60) == 31_000 + 200 + 50  # period 30 ends at 31 s
    every = _stalled_history(ClusterConfig(arrival_outliers=0))
    assert every.expected_arrival_ms(2, 60) == 31_000 + 900 + 50
