"""When the live gateway recomputes its node map by itself: the rule, and what it counts.

What it is for: the gateway keeps the newest ranging and vision rounds of every node
(gateway/calibration/nodemap/received.py gives them as a MEAS.json object) and recomputes
the node map from them without being asked, as often as the measurements justify and no
more. docs/nodemap.md ("The live node map") states the same rule for users.

The rule (`RecomputeRule.due`): a new map is computed when all of these hold
  1. no computation is running (at most one at a time);
  2. at least `min_interval_s` (10 s) have passed since the last one ended, so the node map
     takes at most one computation per 10 s of CPU whatever the traffic (about 0.2 s for the
     thesis' 100 nodes, about 1 s at the 254 nodes a network can address);
  3. there is something to map: at least 3 nodes with ranges (what `calibrate_nodes` needs);
  4. a node has ranges that the last map was computed without (the first map: as soon as
     3 holds), or the measurements changed by at least `min_change` (10 %) of what the last
     map was computed from. A change is a ranged node pair added or lost, a pair whose range
     moved by more than 10 % (five times the radios' ranging error: a node that was moved,
     not noise), or a vision sighting more or fewer at a node.
Requests (POST /api/v1/nodemap) are not bound by 2 and 4; they wait for a running one.

What it guarantees: the decision is a pure function of the two `MeasuredSet`s, the times and
whether a computation runs; it does no I/O and keeps no state of its own.
What it does not do: run the computation (the service runs it off its event loop) or judge
whether a map is good (gateway/calibration/nodemap/ours.py marks good nodes).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["MeasuredSet", "RecomputeRule"]

RANGE_MOVE = 0.10  # a range that moved by more than this share counts as changed


@dataclass(frozen=True, slots=True)
class MeasuredSet:
    """What a MEAS.json object measures: ranges per unordered node pair (metres, the mean of
    both directions when both sent one) and vision sightings per node."""

    nodes: int = 0
    ranges: Mapping[tuple[int, int], float] = field(default_factory=dict)
    sightings: Mapping[int, int] = field(default_factory=dict)

    @classmethod
    def of(cls, meas: Mapping[str, Any]) -> MeasuredSet:
        """From a MEAS.json object (docs/nodemap.md): "nodes", "ranges", "vision"."""
        pairs: dict[tuple[int, int], list[float]] = {}
        for a, b, d in meas.get("ranges", []):
            key = (min(int(a), int(b)), max(int(a), int(b)))
            pairs.setdefault(key, []).append(float(d))
        seen = {int(v["node"]): len(v["seen"]) for v in meas.get("vision", [])}
        return cls(
            nodes=len(meas.get("nodes", [])),
            ranges={k: sum(v) / len(v) for k, v in pairs.items()},
            sightings=seen,
        )

    @property
    def ranged(self) -> frozenset[int]:
        """The nodes with at least one range."""
        return frozenset(n for pair in self.ranges for n in pair)

    @property
    def ranged_nodes(self) -> int:
        return len(self.ranged)

    @property
    def total_sightings(self) -> int:
        return sum(self.sightings.values())

    @property
    def size(self) -> int:
        """Measurements counted by the rule: ranged pairs plus vision sightings."""
        return len(self.ranges) + self.total_sightings

    def changes_since(self, before: MeasuredSet) -> int:
        """Measurements added, lost or moved since `before` (the rule's item 4)."""
        now, then = self.ranges, before.ranges
        changed = len(now.keys() ^ then.keys())
        for pair in now.keys() & then.keys():
            if abs(now[pair] - then[pair]) > RANGE_MOVE * max(then[pair], 1e-9):
                changed += 1
        for node in self.sightings.keys() | before.sightings.keys():
            changed += abs(self.sightings.get(node, 0) - before.sightings.get(node, 0))
        return changed


@dataclass(frozen=True, slots=True)
class RecomputeRule:
    """The module comment's rule; times are the gateway's seconds."""

    min_interval_s: float = 10.0
    min_change: float = 0.10
    min_nodes: int = 3

    def mappable(self, now: MeasuredSet) -> bool:
        """Item 3: enough to compute a map from."""
        return now.ranged_nodes >= self.min_nodes

    def due(
        self,
        now: MeasuredSet,
        last: MeasuredSet | None,
        t: float,
        last_ended: float | None,
        running: bool,
    ) -> bool:
        """Whether to start a computation at gateway time t. last: what the last map was
        computed from (None: no map this run); last_ended: when that computation ended."""
        if running or not self.mappable(now):
            return False
        if last_ended is not None and t - last_ended < self.min_interval_s:
            return False
        if last is None or not now.ranged <= last.ranged:
            return True
        return now.changes_since(last) >= self.min_change * max(last.size, 1)
