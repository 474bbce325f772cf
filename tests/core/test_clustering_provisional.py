"""Provisional groups (ClusterConfig.provisional): emitted while a group is open, in index order
per signature, and without changing the closed groups."""

from __future__ import annotations

from gateway.core.clustering import ClusterConfig, Clusterer
from gateway.core.events import GroupClosed
from gateway.core.pipeline import Pipeline, PipelineConfig

from .test_clustering import _history, view
from .traffic import feed, make_traffic

ON = ClusterConfig(provisional=True)


def test_an_open_group_is_emitted_at_its_second_view_and_again_at_its_third() -> None:
    c = Clusterer(ON)
    _history(c, {1: 100, 2: 200, 3: 300})
    assert c.add(1, [view(1, 20, 10_003)], [20, 21], 11_100) == []
    (p,) = c.add(2, [view(2, 20, 10_011)], [20, 21], 11_200)
    assert (p.index, p.nodes, p.reason, p.closed_at) == (20, (1, 2), "provisional", 11.2)
    assert c.advance(11_250) == []  # nothing new, nothing again
    (g,) = c.add(3, [view(3, 20, 10_005)], [20, 21], 11_300)
    assert (g.nodes, g.reason) == ((1, 2, 3), "complete")  # complete: closed, not provisional
    assert c.stats.provisional == 1


def test_provisional_groups_do_not_change_when_or_how_groups_close() -> None:
    tr = make_traffic(duration_s=60.0, loss=0.2, dup=0.02, reorder_ms=300.0, seed=5)
    cluster_on = PipelineConfig.for_mode("fine", generate_beacons=False)
    cluster_on = PipelineConfig(timesync=cluster_on.timesync, cluster=ON, generate_beacons=False)
    off = feed(Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False)), tr)
    on_pipeline = Pipeline(cluster_on)
    on = feed(on_pipeline, tr)
    assert [e for e in on if isinstance(e, GroupClosed)] == [
        e for e in off if isinstance(e, GroupClosed)
    ]
    assert on_pipeline.clusterer.stats.provisional > 0
    assert not any(isinstance(e, GroupClosed) and e.group.reason == "provisional" for e in on)


def test_a_newer_index_waits_for_an_older_one_that_may_still_give_a_pose() -> None:
    c = Clusterer(ON)
    _history(c, {1: 100, 2: 200, 3: 300})
    # Node 1 saw the robot at both key frames, node 2 only at the second (index 21).
    c.add(1, [view(1, 20, 10_003), view(1, 21, 10_503)], [20, 21], 11_100)
    assert c.add(2, [view(2, 21, 10_511)], [20, 21], 11_200) == []  # 21 waits for 20
    assert c.stats.provisional_held == 1
    # Node 3 gives index 20 its second view: 20 goes out first, then 21 (both now have 2+).
    out = c.add(3, [view(3, 20, 10_005)], [20, 21], 11_290)
    assert [(g.index, g.reason) for g in out] == [(20, "complete"), (21, "complete")]
    c2 = Clusterer(ON)
    _history(c2, {1: 100, 2: 200, 3: 300, 4: 400})
    c2.add(1, [view(1, 20, 10_003), view(1, 21, 10_503)], [20, 21], 11_100)
    assert c2.add(2, [view(2, 21, 10_511)], [20, 21], 11_200) == []
    out = c2.add(3, [view(3, 20, 10_005)], [20, 21], 11_290)  # node 4 still to come
    assert [(g.index, g.nodes, g.reason) for g in out] == [
        (20, (1, 3), "provisional"),
        (21, (1, 2), "provisional"),
    ]


def test_a_held_group_still_closes_on_the_schedule_with_the_older_one() -> None:
    c = Clusterer(ON)
    _history(c, {1: 100, 2: 200, 3: 300})
    c.add(1, [view(1, 20, 10_003), view(1, 21, 10_503)], [20, 21], 11_100)
    assert c.add(2, [view(2, 21, 10_511)], [20, 21], 11_200) == []
    # Node 3's report is lost: given up on the schedule, index 20 closes with one view and
    # 21 (also given up) closes at the same instant; nothing was provisional.
    out = c.advance(11_400)
    assert [(g.index, g.nodes, g.reason) for g in out] == [
        (20, (1,), "schedule"),
        (21, (1, 2), "schedule"),
    ]


def test_the_next_close_is_when_the_missing_report_is_given_up() -> None:
    c = Clusterer(ClusterConfig(arrival_margin_ms=150))
    _history(c, {1: 100, 2: 200})
    c.set_expected(frozenset({1, 2}))
    c.add(1, [view(1, 20, 10_003)], [20, 21], 11_100)
    assert c.next_close_ms() == 11_350  # node 2's arrival offset 200 ms + 150 ms margin
    assert c.advance(11_349) == []
    (g,) = c.advance(11_350)
    assert (g.nodes, g.reason) == ((1,), "schedule")
    assert c.next_close_ms() is None  # nothing open
