"""Streaming clustering of key frames into view groups (the paper, section 5).

Operations. `add(report_key, views, covered, now_ms)` takes the views one DetectionReport
contributes (one per key frame and signature) and the key-frame indices the report covers;
`advance(now_ms)` moves the watermark; `flush()` closes everything at the end of a replay.
Each returns the groups that closed, sorted by (index, signature), so output is
deterministic.

Rules.
- A group is the views of one signature at one key-frame index (claimed time divided by the
  key-frame period). A report covers both indices of its report period even when one key
  frame is not valid, so a node that reported "nothing at this instant" counts as reported.
- A group (an index and a signature) waits only for the nodes that can contribute to it: the
  nodes that saw that signature within the last `seen_within_ms` of key-frame time (and any
  node that already gave it a view). It closes "complete" when each of them has reported
  the index (a report covers both indices of its period, with or without the robot), and
  "schedule" when the ones still missing can no longer report in time: a node's report for
  period j is expected by the start of period j + 1 plus that node's arrival offset (its
  slot plus the link's delivery delay: the largest of its last `arrival_window` reports but
  the `arrival_outliers` largest, so one stall of the link does not set the wait for the
  next 16 s) plus `arrival_margin_ms`. The shell's timer wakes when a group is due
  (`next_close_ms`). A node with no arrival history is waited for up to the watermark
  deadline. Until `set_expected` names a settled node set (the pipeline's start-up), groups
  wait for the watermark.
- Provisional groups (`provisional`, off by default): while a group is open, each time it
  holds two views or more and has gained one since its last emission, it is also emitted
  with reason "provisional" (revision 0, `closed_at` the time of the emission), so a pose can
  go out as soon as two views agree; the group itself still closes as below, with exactly
  the views it would have had without them. A group's first provisional waits while an
  older index of its signature is open with views and has emitted nothing (that index may
  still give the robot's older pose), so per signature the first emission of each index
  (provisional, or the closed group) goes out in index order, except when an older index
  gets its first view, or closes, after a newer one was emitted (counted by the pipeline's
  consumers, bench/bench_latency.py).
- Whatever else happens, an index closes when the watermark passes its deadline
  ("watermark"): the end of the report period after the one that carries it, plus the
  allowed delay. The watermark is the latest receive time seen.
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

Cost. Readiness is kept, not recomputed: each open group's due watermark (its schedule or
watermark deadline) waits in a heap, and a group is looked at again only when something it
depends on changed (a report for its index, a new view of it, a new usual arrival of a node
it waits for, a node entering or leaving its contributors, the node set settling or emptying)
or when its due time comes. So `advance` with nothing due, the shell's timer ticks, costs a
few comparisons, and `add` looks at the groups its report touches. Groups close at the same
watermarks with the same views, and `next_close_ms` is the same, as with a scan of every open
group at every call (tests/core/test_clustering_incremental.py compares the two on random
traffic). An index whose groups have all closed before its deadline is forgotten then, when
the retention window keeps it among the closed ones until that deadline (its later key
frames are revisions either way), so its deadline wakes nothing.
"""

from __future__ import annotations

from bisect import bisect_left, insort
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from heapq import heappop, heappush
from operator import attrgetter

from gateway.core.events import View, ViewGroup
from protocol.messages import unchecked

__all__ = ["ClusterConfig", "ClusterStats", "Clusterer", "make_group"]

# ViewGroup(...) without the frozen dataclass's __init__ (one per group): the same object
# (ViewGroup has no __post_init__; tests/core/test_pipeline_fast_objects.py)
_NEW_GROUP = unchecked(ViewGroup)
_NODE_ID = attrgetter("node_id")


@dataclass(frozen=True, slots=True)
class ClusterConfig:
    keyframe_period_ms: int = 500
    report_period_ms: int = 1000
    allowed_delay_ms: int = 500  # after the last slot of the period that carries an index
    retention_ms: int = 10_000  # closed groups kept so late key frames can revise them
    horizon_ms: int = 5_000  # key frames claiming further ahead of the watermark are dropped
    seq_window: int = 64  # recent (seq, crc) keys per node for the duplicate filter
    seen_within_ms: int = 10_000  # a node that saw a signature this recently can contribute
    arrival_window: int = 16  # reports per node whose arrival offsets give its expected one
    arrival_margin_ms: int = 50  # beyond a node's expected arrival before it is given up
    arrival_outliers: int = 1  # the largest offsets of a node's window left out (a stall)
    provisional: bool = False  # also emit open groups of two views or more ("provisional")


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
    closed_complete: int = 0  # groups closed when every node that could contribute reported
    closed_schedule: int = 0  # ... when the missing ones could no longer report in time
    closed_watermark: int = 0  # ... at the watermark deadline
    provisional: int = 0  # open groups emitted as provisional (ClusterConfig.provisional)
    provisional_held: int = 0  # groups whose first provisional waited for an older index


@dataclass(slots=True)
class _Bucket:
    index: int
    deadline_ms: int
    period_end_ms: int  # end of the report period that carries the index
    first_seen: int  # the oldest index of a view that makes a node a contributor
    reported: set[int] = field(default_factory=set)
    views: dict[int, dict[int, View]] = field(default_factory=dict)  # sig -> node -> view
    closed: set[int] = field(default_factory=set)  # signatures whose group has closed
    sent: dict[int, int] = field(default_factory=dict)  # sig -> views in its last provisional
    held: set[int] = field(default_factory=set)  # signatures whose provisional waited (order)
    # of each open group that was looked at and must wait: its due watermark and the nodes it
    # waits for (none before the node set settles), as of that look (see Clusterer.advance)
    due: dict[int, int] = field(default_factory=dict)
    waiting: dict[int, set[int]] = field(default_factory=dict)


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
    views = tuple(sorted(views, key=_NODE_ID))
    claimed = [v.t_claimed for v in views]
    est = [v.t_est for v in views]
    first = views[0]
    return _NEW_GROUP(
        first.signature,
        first.index,
        first.index * period_ms / 1000.0,
        round(sum(est) / len(est), 6),  # t
        round((max(claimed) - min(claimed)) * 1000.0, 6),  # t_u_ms
        round((max(est) - min(est)) * 1000.0, 6),  # spread_est_ms
        views,
        late,
        revision,
        closed_at,
        reason,
    )


class Clusterer:
    """Groups views by (index, signature); see the module docstring."""

    __slots__ = (
        "_arrivals",
        "_arrivals_ordered",
        "_closed",
        "_closed_order",
        "_deadlines",
        "_dirty",
        "_dirty_all",
        "_due",
        "_expected",
        "_last_view",
        "_next_close",
        "_open",
        "_provisional_stale",
        "_seen",
        "_usual",
        "_view_order",
        "_wake",
        "config",
        "stats",
        "watermark_ms",
    )

    def __init__(self, config: ClusterConfig | None = None) -> None:
        self.config = config or ClusterConfig()
        self._open: dict[int, _Bucket] = {}
        self._closed: dict[int, dict[int, ViewGroup]] = {}
        self._seen: dict[int, OrderedDict[tuple[int, int], None]] = {}
        self._expected: frozenset[int] = frozenset()
        # signature -> node -> newest index of a view; node -> recent arrival offsets (ms),
        # and the usual one of them (expected_arrival_ms)
        self._last_view: dict[int, dict[int, int]] = {}
        self._arrivals: dict[int, deque[int]] = {}
        self._usual: dict[int, int] = {}
        self._arrivals_ordered: dict[int, list[int]] = {}  # node -> its arrivals, ascending
        # Min-heaps; an entry that no longer matches the state is dropped when it comes up.
        self._deadlines: list[tuple[int, int]] = []  # (deadline_ms, index) of open indices
        self._due: list[tuple[int, int, int]] = []  # (due, index, signature) of waiting groups
        self._closed_order: list[int] = []  # the indices in _closed
        self._view_order: list[tuple[int, int, int]] = []  # (index, signature, node), _last_view
        # groups to look at in the next advance, (index, signature); or all of them
        self._dirty: set[tuple[int, int]] = set()
        self._dirty_all = False
        self._provisional_stale = False  # views or open groups changed since _provisionals
        # the lowest watermark at which a heap's top needs work (advance); 0 after an add
        self._wake = 0
        self._next_close: int | None = None  # next_close_ms
        self.watermark_ms = 0
        self.stats = ClusterStats()

    def sizes(self) -> dict[str, int]:
        self._forget_closed()
        return {
            "open_indices": len(self._open),
            "open_views": sum(len(d) for b in self._open.values() for d in b.views.values()),
            "closed_indices": len(self._closed),
            "closed_groups": sum(len(d) for d in self._closed.values()),
            "seen_keys": sum(len(d) for d in self._seen.values()),
            "seen_nodes": len(self._seen),
            "tracked_signatures": len(self._last_view),
            "arrival_nodes": len(self._arrivals),
            "heap_entries": len(self._deadlines)
            + len(self._due)
            + len(self._closed_order)
            + len(self._view_order),
        }

    def set_expected(self, nodes: frozenset[int]) -> None:
        """The nodes that could contribute to an index (active and synced)."""
        if nodes is self._expected:
            return
        if bool(nodes) != bool(self._expected):
            self._dirty_all = True  # groups wait for the watermark only while there are none
        self._expected = nodes

    @property
    def has_expected(self) -> bool:
        """Whether `set_expected` last named any node (groups wait only for the watermark
        while it names none)."""
        return bool(self._expected)

    def deadline_ms(self, index: int) -> int:
        cfg = self.config
        start = (index * cfg.keyframe_period_ms // cfg.report_period_ms) * cfg.report_period_ms
        return start + 2 * cfg.report_period_ms + cfg.allowed_delay_ms

    def _period_end_ms(self, index: int) -> int:
        cfg = self.config
        start = (index * cfg.keyframe_period_ms // cfg.report_period_ms) * cfg.report_period_ms
        return start + cfg.report_period_ms

    def expected_arrival_ms(self, node_id: int, index: int) -> int:
        """When `node_id`'s report covering `index` is given up (the watermark deadline for a
        node with no arrival history yet)."""
        usual = self._usual.get(node_id)
        if usual is None:
            return self.deadline_ms(index)
        end = self._period_end_ms(index)
        return min(self.deadline_ms(index), end + usual + self.config.arrival_margin_ms)

    def contributors(self, index: int, signature: int) -> set[int]:
        """Nodes that saw `signature` within `seen_within_ms` before the instant `index`."""
        cfg = self.config
        first = index - cfg.seen_within_ms // cfg.keyframe_period_ms
        last = self._last_view.get(signature, {})
        return {n for n, i in last.items() if i >= first}

    def _note_arrival(self, node_id: int, covered: list[int], now_ms: int) -> None:
        if not covered:
            return
        cfg = self.config
        offset = now_ms - self._period_end_ms(max(covered))
        if offset < 0 or offset > cfg.report_period_ms + cfg.allowed_delay_ms:
            return  # early (a clock error) or retried past any schedule: not a slot arrival
        arrivals = self._arrivals.get(node_id)
        if arrivals is None:
            arrivals = self._arrivals[node_id] = deque(maxlen=cfg.arrival_window)
            ordered = self._arrivals_ordered[node_id] = []
        else:
            ordered = self._arrivals_ordered[node_id]
        if len(arrivals) == arrivals.maxlen:  # its oldest leaves the window
            del ordered[bisect_left(ordered, arrivals[0])]
        arrivals.append(offset)
        insort(ordered, offset)
        skip = cfg.arrival_outliers
        # the largest but the `skip` largest (the largest of all when there are no more)
        usual = ordered[-1] if len(ordered) <= skip else ordered[-1 - skip]
        if self._usual.get(node_id) != usual:
            self._usual[node_id] = usual
            for bucket in self._open.values():  # the groups that wait for the node
                for sig, waiting in bucket.waiting.items():
                    if node_id in waiting:
                        self._dirty.add((bucket.index, sig))

    def _note_views(self, views: list[View]) -> None:
        # A node that saw the signature at `old` already counts for every open index up to
        # old + span; only a node new to the newest open indices changes a group's contributors.
        span = self.config.seen_within_ms // self.config.keyframe_period_ms
        newest = max(self._open, default=None)
        for v in views:
            sig, node, index = v.signature, v.node_id, v.index
            per_node = self._last_view.get(sig)
            old = None if per_node is None else per_node.get(node)
            if (-1 if old is None else old) >= index:
                continue
            if per_node is None:
                per_node = self._last_view[sig] = {}
            per_node[node] = index
            heappush(self._view_order, (index, sig, node))
            if newest is None or (old is not None and old + span >= newest):
                continue
            for bucket in self._open.values():  # groups of which the node becomes a contributor
                first = bucket.first_seen
                if index >= first and (old is None or old < first) and sig in bucket.views:
                    self._dirty.add((bucket.index, sig))

    def _forget_old_views(self, oldest: int) -> None:
        """Forget which nodes saw a signature before index `oldest`; drop the entries of
        `_view_order` at its top that a newer view of the same node superseded."""
        order = self._view_order
        while order:
            index, sig, node = order[0]
            per_node = self._last_view.get(sig)
            if per_node is not None and per_node.get(node) == index and index >= oldest:
                return
            heappop(order)
            if per_node is None or per_node.get(node) != index:
                continue  # the node has seen it since
            del per_node[node]
            if not per_node:
                del self._last_view[sig]
            for bucket in self._open.values():  # groups of which the node was a contributor
                if index >= bucket.first_seen and sig in bucket.views:
                    self._dirty.add((bucket.index, sig))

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

    def _closed_index(self, index: int) -> dict[int, ViewGroup]:
        """The closed groups of `index` (signature -> latest revision), kept from now on."""
        closed = self._closed.get(index)
        if closed is None:
            closed = self._closed[index] = {}
            heappush(self._closed_order, index)
        return closed

    def _open_index(self, index: int) -> _Bucket:
        cfg = self.config
        first = index - cfg.seen_within_ms // cfg.keyframe_period_ms
        deadline = self.deadline_ms(index)
        bucket = self._open[index] = _Bucket(index, deadline, self._period_end_ms(index), first)
        heappush(self._deadlines, (deadline, index))
        return bucket

    def add(
        self, node_id: int, views: list[View], covered: list[int], now_ms: int
    ) -> list[ViewGroup]:
        """Views of one (non-duplicate) report of `node_id`; returns groups closed by it."""
        cfg = self.config
        self.stats.reports += 1
        # as of the last advance, which may have left it to this call
        order = self._closed_order
        if order and order[0] * cfg.keyframe_period_ms < self.watermark_ms - cfg.retention_ms:
            self._forget_closed()
        if now_ms > self.watermark_ms:
            self.watermark_ms = now_ms
        wm = self.watermark_ms
        out: list[ViewGroup] = []
        self._note_arrival(node_id, covered, now_ms)
        self._note_views(views)
        dirty = self._dirty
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
                    self._closed_index(index)
                    out.extend(self._revise(index, vs, wm))
                    continue
                bucket = self._open_index(index)
            if node_id not in bucket.reported:
                bucket.reported.add(node_id)
                for sig, waiting in bucket.waiting.items():
                    if node_id in waiting:
                        dirty.add((index, sig))
            for v in vs:
                if v.signature in bucket.closed:
                    out.extend(self._revise(index, [v], wm))
                    continue
                per_sig = bucket.views.setdefault(v.signature, {})
                if v.node_id in per_sig:
                    self.stats.duplicate_views += 1
                    continue
                per_sig[v.node_id] = v
                dirty.add((index, v.signature))
                self._provisional_stale = True
        self._wake = 0  # whatever the report changed, advance looks
        out.extend(self.advance(now_ms))
        out.sort(key=lambda g: (g.index, g.signature, g.revision))
        return out

    def _revise(self, index: int, vs: list[View], wm: int) -> list[ViewGroup]:
        closed = self._closed_index(index)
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

    def _close_group(self, bucket: _Bucket, sig: int, reason: str, wm: int) -> ViewGroup:
        g = make_group(
            tuple(bucket.views.pop(sig).values()),
            late=False,
            revision=0,
            closed_at=wm / 1000.0,
            reason=reason,
            period_ms=self.config.keyframe_period_ms,
        )
        bucket.closed.add(sig)
        bucket.due.pop(sig, None)
        bucket.waiting.pop(sig, None)
        self._provisional_stale = True
        self._closed_index(bucket.index)[sig] = g
        self.stats.groups += 1
        if reason == "complete":
            self.stats.closed_complete += 1
        elif reason == "schedule":
            self.stats.closed_schedule += 1
        elif reason == "watermark":
            self.stats.closed_watermark += 1
        return g

    def _can_forget_early(self, bucket: _Bucket) -> bool:
        """Whether the bucket of an index whose groups have all closed can go before its
        deadline. Every later key frame of the index is a revision of its closed groups
        (`add` asks `_closed` first), and the index stays in `_closed` at least until its
        deadline if the retention window reaches that far; then nothing reads the bucket
        again, and its deadline (left in the heap) finds no bucket."""
        cfg = self.config
        return bucket.index * cfg.keyframe_period_ms + cfg.retention_ms >= bucket.deadline_ms

    def _close(self, bucket: _Bucket, reason: str, wm: int) -> list[ViewGroup]:
        """Close every group of the index still open and forget the index's bucket."""
        del self._open[bucket.index]
        self._closed_index(bucket.index)
        return [self._close_group(bucket, sig, reason, wm) for sig in sorted(bucket.views)]

    def _ready(self, bucket: _Bucket, sig: int, wm: int) -> tuple[str | None, int]:
        """Why the group (bucket.index, sig) can close now (None while it must wait), and the
        watermark at which it will close if nothing arrives before. Keeps the nodes it waits
        for in `bucket.waiting`."""
        if not self._expected:
            bucket.waiting[sig] = set()
            return None, bucket.deadline_ms  # the node set has not settled: the watermark
        first = bucket.first_seen  # contributors(), with the bucket's numbers
        last = self._last_view.get(sig)
        if not last:
            waiting = set()
        elif min(last.values()) >= first:  # the usual case: every node saw it recently
            waiting = set(last)
        else:
            waiting = {n for n, i in last.items() if i >= first}
        waiting.update(bucket.views[sig])
        waiting -= bucket.reported
        bucket.waiting[sig] = waiting
        if not waiting:
            return "complete", wm
        # the latest expected_arrival_ms of the nodes waited for (min(deadline, ...) rises
        # with the usual arrival, so it is taken of the latest usual one)
        usual = self._usual
        latest = -1
        for n in waiting:
            offset = usual.get(n)
            if offset is None:  # no arrival history: the watermark deadline
                return ("schedule" if bucket.deadline_ms <= wm else None), bucket.deadline_ms
            if offset > latest:
                latest = offset
        due = min(bucket.deadline_ms, bucket.period_end_ms + latest + self.config.arrival_margin_ms)
        return ("schedule" if due <= wm else None), due

    def next_close_ms(self) -> int | None:
        """The earliest watermark at which `advance` would close a group open now, if no report
        came before it (its schedule or watermark deadline); None when no group is open. As
        of the last `advance` (every `add` ends with one). The shell's timer wakes then, so a
        missing report is given up when it is due, not at the next periodic tick."""
        return self._next_close

    def idle_below_ms(self) -> int:
        """A watermark below which `advance`, with nothing added before it, does nothing but
        move the watermark: no group is due and nothing changed since the last call (0 when
        something did). What the timer's idle ticks are skipped by (gateway/io/replay.py)."""
        if self._dirty or self._dirty_all:
            return 0
        return self._wake

    def pass_time(self, now_ms: int) -> None:
        """`advance(now_ms)` below `idle_below_ms()`: only the watermark moves."""
        if now_ms > self.watermark_ms:
            self.watermark_ms = now_ms

    def advance(self, now_ms: int) -> list[ViewGroup]:
        """Close the groups the schedule or the watermark allows; forget old closed ones.

        Looks at the groups whose due watermark has come and those something changed for
        since (`_dirty`); every other open group would still wait (module docstring, Cost)."""
        if now_ms > self.watermark_ms:
            self.watermark_ms = now_ms
        wm = self.watermark_ms
        if wm < self._wake and not self._dirty and not self._dirty_all:
            return []  # nothing due, nothing changed (the timer's ticks)
        out: list[ViewGroup] = []
        deadlines = self._deadlines
        while deadlines and deadlines[0][0] <= wm:
            bucket = self._open.get(heappop(deadlines)[1])
            if bucket is not None:
                out.extend(self._close(bucket, "watermark", wm))
        due = self._due
        todo = self._dirty
        if self._dirty_all:
            self._dirty_all = False
            todo.update((i, sig) for i, b in self._open.items() for sig in b.views)
        while due and due[0][0] <= wm:
            at, index, sig = heappop(due)
            bucket = self._open.get(index)
            if bucket is not None and bucket.due.get(sig) == at:
                todo.add((index, sig))
        if todo:
            self._dirty = set()
            for index, sig in todo:
                bucket = self._open.get(index)
                if bucket is None or sig not in bucket.views:
                    continue  # closed meanwhile
                reason, at = self._ready(bucket, sig, wm)
                if reason is not None:
                    out.append(self._close_group(bucket, sig, reason, wm))
                    if not bucket.views and self._can_forget_early(bucket):
                        del self._open[index]  # its last group closed (see _can_forget_early)
                elif bucket.due.get(sig) != at:
                    bucket.due[sig] = at
                    heappush(due, (at, index, sig))
        if len(out) > 1:
            out.sort(key=lambda g: (g.index, g.signature))
        while due:  # every waiting group has one entry of its due watermark (> wm) in `due`
            at, index, sig = due[0]
            bucket = self._open.get(index)
            if bucket is not None and bucket.due.get(sig) == at:
                break
            heappop(due)
        self._next_close = due[0][0] if due else None
        cfg = self.config
        if self._provisional_stale:
            # else nothing a provisional depends on changed since the last scan: none to emit
            self._provisional_stale = False
            if cfg.provisional:
                out.extend(self._provisionals(wm))
        order = self._closed_order
        if order and order[0] * cfg.keyframe_period_ms < wm - cfg.retention_ms:
            self._forget_closed()
        self._forget_old_views((wm - cfg.retention_ms) // cfg.keyframe_period_ms)
        # the next watermark at which a deadline, a due group or a contributor's expiry comes
        # (closed groups are forgotten when next looked at: add, sizes); wm + 1 if none
        while deadlines and deadlines[0][1] not in self._open:
            heappop(deadlines)  # a bucket forgotten before its deadline (_can_forget_early)
        wake = deadlines[0][0] if deadlines else None
        if self._view_order:
            at = cfg.retention_ms + (self._view_order[0][0] + 1) * cfg.keyframe_period_ms
            if wake is None or at < wake:
                wake = at
        if due and (wake is None or due[0][0] < wake):
            wake = due[0][0]
        self._wake = wm + 1 if wake is None else wake
        return out

    def _forget_closed(self) -> None:
        """Forget the closed groups of indices older than the retention window."""
        horizon = self.watermark_ms - self.config.retention_ms
        order, period = self._closed_order, self.config.keyframe_period_ms
        while order and order[0] * period < horizon:
            self._closed.pop(heappop(order), None)

    def _provisionals(self, wm: int) -> list[ViewGroup]:
        """Open groups of two views or more that gained a view since their last provisional
        emission. The first provisional of (index, signature) waits while an older index of
        that signature is open with views and has emitted nothing yet (it may still give the
        robot's older first pose), so per signature first emissions go out in index order."""
        out: list[ViewGroup] = []
        blocked: set[int] = set()  # signatures with an older open group not yet emitted
        for index in sorted(self._open):
            bucket = self._open[index]
            for sig in sorted(bucket.views):
                views = bucket.views[sig]
                sent = bucket.sent.get(sig, 0)
                if len(views) >= 2 and len(views) > sent:
                    if sent == 0 and sig in blocked:
                        if sig not in bucket.held:
                            bucket.held.add(sig)
                            self.stats.provisional_held += 1
                    else:
                        bucket.sent[sig] = len(views)
                        self.stats.provisional += 1
                        out.append(self._provisional(index, views, wm))
                        sent = len(views)
                if sent == 0:
                    blocked.add(sig)
        return out

    def _provisional(self, index: int, views: dict[int, View], wm: int) -> ViewGroup:
        return make_group(
            tuple(views.values()),
            late=False,
            revision=0,
            closed_at=wm / 1000.0,
            reason="provisional",
            period_ms=self.config.keyframe_period_ms,
        )

    def flush(self) -> list[ViewGroup]:
        """Close every open index (end of a replay)."""
        out: list[ViewGroup] = []
        for index in sorted(self._open):
            out.extend(self._close(self._open[index], "flush", self.watermark_ms))
        self._wake = 0
        return out
