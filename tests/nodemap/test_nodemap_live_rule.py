"""The live node map's recompute rule (gateway/calibration/nodemap/live.py), on MEAS.json
objects of the emulator's thesis grid."""

from __future__ import annotations

import copy
from typing import Any

from gateway.calibration.nodemap.live import MeasuredSet, RecomputeRule
from gateway.emulator.grid_world import generate_grid


def _grid(n: int = 6) -> dict[str, Any]:
    return dict(generate_grid(0, n=n).measurements())


def test_counts_pairs_once_whichever_direction_sent_them() -> None:
    meas = {
        "nodes": [1, 2, 3],
        "ranges": [[1, 2, 3.0], [2, 1, 3.2], [1, 3, 4.0]],
        "vision": [{"node": 1, "seen": [[3.0, 0.0], [4.0, 1.57]]}, {"node": 3, "seen": []}],
    }
    m = MeasuredSet.of(meas)
    assert m.nodes == 3 and m.ranged_nodes == 3
    assert dict(m.ranges) == {(1, 2): 3.1, (1, 3): 4.0}
    assert m.total_sightings == 2 and m.size == 4


def test_first_map_as_soon_as_three_nodes_have_ranges_then_at_most_every_interval() -> None:
    rule = RecomputeRule()
    two = MeasuredSet.of({"nodes": [1, 2], "ranges": [[1, 2, 1.0]], "vision": []})
    assert not rule.due(two, None, 100.0, None, running=False)
    grid = MeasuredSet.of(_grid())
    assert rule.due(grid, None, 0.5, None, running=False)
    assert not rule.due(grid, None, 0.5, None, running=True)  # one at a time
    # the whole grid is new against an empty last map, but within the interval: wait
    empty = MeasuredSet()
    assert not rule.due(grid, empty, 5.0, last_ended=0.0, running=False)
    assert rule.due(grid, empty, 10.0, last_ended=0.0, running=False)


def test_only_a_tenth_of_the_measurements_changed_recomputes() -> None:
    rule = RecomputeRule()
    meas = _grid()
    last = MeasuredSet.of(meas)
    assert last.changes_since(last) == 0
    assert not rule.due(last, last, 1000.0, 0.0, running=False)
    # new noise on every range (2 %, like a new ranging round) is no change
    noisy = copy.deepcopy(meas)
    for r in noisy["ranges"]:
        r[2] *= 1.02
    assert MeasuredSet.of(noisy).changes_since(last) == 0
    # a node moved: its ranges change by far more than 10 %
    need = rule.min_change * last.size
    moved = copy.deepcopy(meas)
    hit = 0
    for r in moved["ranges"]:
        if hit < need - 1:
            r[2] *= 1.5
            hit += 1
    just_under = MeasuredSet.of(moved)
    assert just_under.changes_since(last) == hit
    assert not rule.due(just_under, last, 1000.0, 0.0, running=False)
    moved["vision"][0]["seen"].append([1.0, 0.0])  # one sighting more: the tenth is reached
    assert rule.due(MeasuredSet.of(moved), last, 1000.0, 0.0, running=False)


def test_a_node_the_last_map_lacks_recomputes_however_small_the_change() -> None:
    rule = RecomputeRule()
    meas = _grid(10)
    newcomer = meas["nodes"][-1]
    without = {
        "nodes": meas["nodes"][:-1],
        "ranges": [r for r in meas["ranges"] if newcomer not in r[:2]],
        "vision": [v for v in meas["vision"] if v["node"] != newcomer],
    }
    last, now = MeasuredSet.of(without), MeasuredSet.of(meas)
    assert now.changes_since(last) < rule.min_change * last.size  # a corner node: 3 pairs
    assert rule.due(now, last, 1000.0, 0.0, running=False)
    assert not rule.due(now, last, 5.0, 0.0, running=False)  # still at most once per 10 s


def test_nodes_that_go_away_count_as_changes() -> None:
    meas = _grid()
    last = MeasuredSet.of(meas)
    gone = {n for n in meas["nodes"][:4]}
    fewer = {
        "nodes": [n for n in meas["nodes"] if n not in gone],
        "ranges": [r for r in meas["ranges"] if r[0] not in gone and r[1] not in gone],
        "vision": [v for v in meas["vision"] if v["node"] not in gone],
    }
    now = MeasuredSet.of(fewer)
    lost_pairs = len(last.ranges) - len(now.ranges)
    lost_sightings = last.total_sightings - now.total_sightings
    assert lost_pairs > 0 and now.changes_since(last) == lost_pairs + lost_sightings
