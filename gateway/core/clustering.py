"""Streaming clustering of key frames into view groups (issue 4; paper section 5).

Operations. `add(report_key, views, covered, now_ms)` takes the views one DetectionReport
contributes (one per key frame and signature) and the key-frame indices the report covers;
`advance(now_ms)` moves the watermark; `flush()` closes everything at the end of a replay.
Each returns the groups that closed, sorted by (index, signature), so output is
deterministic.

Rules.
- A group is the views of one signature at one key-frame index (claimed time divided by the
  key-frame period). A report covers both indices of its report period even when one key
  frame is not valid, so a node that reported "nothing at this instant" counts as reported.
- An index closes when every expected node has reported it ("complete") or when the
  watermark passes its deadline ("watermark"): the end of the report period that carries
  it, plus the allowed delay. The watermark is the latest receive time seen.
- A report already seen (same node, sequence number and CRC: a duplicate delivery) is
  dropped whole; a second view of the same node in one group is dropped too.
- A key frame for an index that closed less than `retention_ms` ago is counted late and
  produces a revised group (`late=True`, revision + 1) holding the old views and the new.
  Older ones are counted `too_late`; ones claiming more than `horizon_ms` ahead of the
  watermark are counted `out_of_window`. Both are dropped.

Memory. Open indices lie inside [watermark - retention, watermark + horizon], closed ones
inside the retention window, and the duplicate filter keeps `seq_window` keys per node, so
every structure is bounded by the windows and the number of node ids (at most 254),
however long the run and whatever arrives. `sizes()` reports the structure sizes.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

from gateway.core.events import View, ViewGroup

__all__ = ["ClusterConfig", "ClusterStats", "Clusterer", "make_group"]


@dataclass(frozen=True, slots=True)
class ClusterConfig:
    keyframe_period_ms: int = 500
    report_period_ms: int = 1000
    allowed_delay_ms: int = 500  # after the last slot of the period that carries an index
    retention_ms: int = 10_000  # closed groups kept so late key frames can revise them
    horizon_ms: int = 5_000  # key frames claiming further ahead of the watermark are dropped
    seq_window: int = 64  # recent (seq, crc) keys per node for the duplicate filter


@dataclass(slots=True)
class ClusterStats:
    reports: int = 0
    duplicates: int = 0  # whole reports delivered twice
    duplicate_views: int = 0  # a node already in the group
    key_frames: int = 0
    late: int = 0
    too_late: int = 0
    out_of_window: int = 0
    groups: int = 0
    revisions: int = 0


@dataclass(slots=True)
class _Bucket:
    index: int
    deadline_ms: int
    reported: set[int] = field(default_factory=set)
    views: dict[int, dict[int, View]] = field(default_factory=dict)  # sig -> node -> view


def make_group(
    views: tuple[View, ...],
    *,
    late: bool,
    revision: int,
    closed_at: float,
    reason: str,
    period_ms: int,
) -> ViewGroup:
    """A ViewGroup of `views` (all of one index and signature), sorted by node id."""
    views = tuple(sorted(views, key=lambda v: v.node_id))
    claimed = [v.t_claimed for v in views]
    est = [v.t_est for v in views]
    first = views[0]
    return ViewGroup(
        signature=first.signature,
        index=first.index,
        instant=first.index * period_ms / 1000.0,
        t=round(sum(est) / len(est), 6),
        t_u_ms=round((max(claimed) - min(claimed)) * 1000.0, 6),
        spread_est_ms=round((max(est) - min(est)) * 1000.0, 6),
        views=views,
        late=late,
        revision=revision,
        closed_at=closed_at,
        reason=reason,
    )


class Clusterer:
    """Groups views by (index, signature); see the module docstring."""

    __slots__ = ("_closed", "_expected", "_open", "_seen", "config", "stats", "watermark_ms")

    def __init__(self, config: ClusterConfig | None = None) -> None:
        self.config = config or ClusterConfig()
        self._open: dict[int, _Bucket] = {}
        self._closed: OrderedDict[int, dict[int, ViewGroup]] = OrderedDict()
        self._seen: dict[int, OrderedDict[tuple[int, int], None]] = {}
        self._expected: frozenset[int] = frozenset()
        self.watermark_ms = 0
        self.stats = ClusterStats()

    def sizes(self) -> dict[str, int]:
        return {
            "open_indices": len(self._open),
            "open_views": sum(len(d) for b in self._open.values() for d in b.views.values()),
            "closed_indices": len(self._closed),
            "closed_groups": sum(len(d) for d in self._closed.values()),
            "seen_keys": sum(len(d) for d in self._seen.values()),
            "seen_nodes": len(self._seen),
        }

    def set_expected(self, nodes: frozenset[int]) -> None:
        """The nodes that could contribute to an index (active and synced)."""
        self._expected = nodes

    def deadline_ms(self, index: int) -> int:
        cfg = self.config
        start = (index * cfg.keyframe_period_ms // cfg.report_period_ms) * cfg.report_period_ms
        return start + 2 * cfg.report_period_ms + cfg.allowed_delay_ms

    def seen(self, node_id: int, seq: int, crc: int) -> bool:
        """True if (node, seq, crc) was seen recently (remembers nothing)."""
        seen = self._seen.get(node_id)
        return seen is not None and (seq, crc) in seen

    def is_duplicate(self, node_id: int, seq: int, crc: int) -> bool:
        """True if (node, seq, crc) was seen recently; else remembers it."""
        seen = self._seen.get(node_id)
        if seen is None:
            seen = self._seen[node_id] = OrderedDict()
        key = (seq, crc)
        if key in seen:
            self.stats.duplicates += 1
            return True
        seen[key] = None
        if len(seen) > self.config.seq_window:
            seen.popitem(last=False)
        return False

    def add(
        self, node_id: int, views: list[View], covered: list[int], now_ms: int
    ) -> list[ViewGroup]:
        """Views of one (non-duplicate) report of `node_id`; returns groups closed by it."""
        cfg = self.config
        self.stats.reports += 1
        self.watermark_ms = max(self.watermark_ms, now_ms)
        wm = self.watermark_ms
        out: list[ViewGroup] = []
        by_index: dict[int, list[View]] = {i: [] for i in covered}
        for v in views:
            by_index.setdefault(v.index, []).append(v)
        for index in sorted(by_index):
            vs = by_index[index]
            self.stats.key_frames += len(vs)
            t_ms = index * cfg.keyframe_period_ms
            if t_ms > wm + cfg.horizon_ms:
                self.stats.out_of_window += len(vs)
                continue
            if index in self._closed:
                out.extend(self._revise(index, vs, wm))
                continue
            bucket = self._open.get(index)
            if bucket is None:
                if self.deadline_ms(index) <= wm:
                    # first word of an index whose deadline passed: late or too late
                    if t_ms < wm - cfg.retention_ms:
                        self.stats.too_late += len(vs)
                        continue
                    self._closed[index] = {}
                    out.extend(self._revise(index, vs, wm))
                    continue
                bucket = self._open[index] = _Bucket(index, self.deadline_ms(index))
            bucket.reported.add(node_id)
            for v in vs:
                per_sig = bucket.views.setdefault(v.signature, {})
                if v.node_id in per_sig:
                    self.stats.duplicate_views += 1
                    continue
                per_sig[v.node_id] = v
            if self._expected and self._expected <= bucket.reported:
                out.extend(self._close(bucket, "complete", wm))
        out.extend(self.advance(now_ms))
        out.sort(key=lambda g: (g.index, g.signature, g.revision))
        return out

    def _revise(self, index: int, vs: list[View], wm: int) -> list[ViewGroup]:
        closed = self._closed[index]
        out: list[ViewGroup] = []
        for v in vs:
            self.stats.late += 1
            old = closed.get(v.signature)
            if old is not None and any(x.node_id == v.node_id for x in old.views):
                self.stats.duplicate_views += 1
                continue
            views = (*old.views, v) if old is not None else (v,)
            revision = old.revision + 1 if old is not None else 0
            g = make_group(
                views,
                late=True,
                revision=revision,
                closed_at=wm / 1000.0,
                reason="late",
                period_ms=self.config.keyframe_period_ms,
            )
            closed[v.signature] = g
            self.stats.revisions += 1
            out.append(g)
        return out

    def _close(self, bucket: _Bucket, reason: str, wm: int) -> list[ViewGroup]:
        del self._open[bucket.index]
        groups: dict[int, ViewGroup] = {}
        for sig in sorted(bucket.views):
            per_node = bucket.views[sig]
            if not per_node:
                continue
            groups[sig] = make_group(
                tuple(per_node.values()),
                late=False,
                revision=0,
                closed_at=wm / 1000.0,
                reason=reason,
                period_ms=self.config.keyframe_period_ms,
            )
        self._closed[bucket.index] = groups
        self.stats.groups += len(groups)
        return list(groups.values())

    def advance(self, now_ms: int) -> list[ViewGroup]:
        """Close every index whose deadline the watermark passed; forget old closed ones."""
        self.watermark_ms = max(self.watermark_ms, now_ms)
        wm = self.watermark_ms
        out: list[ViewGroup] = []
        for index in sorted(i for i, b in self._open.items() if b.deadline_ms <= wm):
            out.extend(self._close(self._open[index], "watermark", wm))
        horizon = wm - self.config.retention_ms
        stale = [i for i in self._closed if i * self.config.keyframe_period_ms < horizon]
        for i in stale:
            del self._closed[i]
        return out

    def flush(self) -> list[ViewGroup]:
        """Close every open index (end of a replay)."""
        out: list[ViewGroup] = []
        for index in sorted(self._open):
            out.extend(self._close(self._open[index], "flush", self.watermark_ms))
        return out
