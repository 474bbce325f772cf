"""The clusterer keeps readiness (due-time heap, groups looked at when something they depend on
changes): it must close the same groups at the same watermarks, and give the same
next_close_ms, as a scan of every open group at every call. `_ScanEveryGroup` is that scan, the
clusterer as it was before (same rules, module docstring of gateway/core/clustering.py); both
get the same random traffic (fixed seeds): lost, stalled, late, duplicated and far-future
reports, robots leaving and entering views (contributors expiring while groups are open), the
node set settling and emptying, the timer's ticks and its due-time wake-ups."""

from __future__ import annotations

import dataclasses
import random
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import pytest

from gateway.core.clustering import ClusterConfig, Clusterer, ClusterStats, make_group
from gateway.core.events import View, ViewGroup
from protocol.messages import Block


@dataclass(slots=True)
class _ScanBucket:
    index: int
    deadline_ms: int
    reported: set[int] = field(default_factory=set)
    views: dict[int, dict[int, View]] = field(default_factory=dict)  # sig -> node -> view
    closed: set[int] = field(default_factory=set)  # signatures whose group has closed
    sent: dict[int, int] = field(default_factory=dict)  # sig -> views in its last provisional
    held: set[int] = field(default_factory=set)  # signatures whose provisional waited (order)


class _ScanEveryGroup:
    """The clusterer as it was before it kept readiness: every call looks at every open group."""

    __slots__ = (
        "_arrivals",
        "_closed",
        "_expected",
        "_last_view",
        "_next_close",
        "_open",
        "config",
        "stats",
        "watermark_ms",
    )

    def __init__(self, config: ClusterConfig | None = None) -> None:
        self.config = config or ClusterConfig()
        self._open: dict[int, _ScanBucket] = {}
        self._closed: OrderedDict[int, dict[int, ViewGroup]] = OrderedDict()
        self._expected: frozenset[int] = frozenset()
        # signature -> node -> newest index of a view; node -> recent arrival offsets (ms)
        self._last_view: dict[int, dict[int, int]] = {}
        self._arrivals: dict[int, deque[int]] = {}
        self._next_close: int | None = None  # next_close_ms
        self.watermark_ms = 0
        self.stats = ClusterStats()

    def sizes(self) -> dict[str, int]:
        return {
            # the kept clusterer forgets an index whose groups have all closed, before its
            # deadline, when the retention window keeps it among the closed ones until then
            "open_indices": sum(
                1
                for b in self._open.values()
                if b.views
                or not b.closed
                or b.index * self.config.keyframe_period_ms + self.config.retention_ms
                < b.deadline_ms
            ),
            "open_views": sum(len(d) for b in self._open.values() for d in b.views.values()),
            "closed_indices": len(self._closed),
            "closed_groups": sum(len(d) for d in self._closed.values()),
            "tracked_signatures": len(self._last_view),
            "arrival_nodes": len(self._arrivals),
        }

    def set_expected(self, nodes: frozenset[int]) -> None:
        """The nodes that could contribute to an index (active and synced)."""
        self._expected = nodes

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
        arrivals = self._arrivals.get(node_id)
        if not arrivals:
            return self.deadline_ms(index)
        end = self._period_end_ms(index)
        skip = self.config.arrival_outliers
        usual = max(arrivals) if len(arrivals) <= skip else sorted(arrivals)[-1 - skip]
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
        offset = now_ms - self._period_end_ms(max(covered))
        if offset < 0 or offset > self.config.report_period_ms + self.config.allowed_delay_ms:
            return  # early (a clock error) or retried past any schedule: not a slot arrival
        arrivals = self._arrivals.get(node_id)
        if arrivals is None:
            arrivals = self._arrivals[node_id] = deque(maxlen=self.config.arrival_window)
        arrivals.append(offset)

    def _note_views(self, views: list[View]) -> None:
        for v in views:
            per_node = self._last_view.setdefault(v.signature, {})
            if per_node.get(v.node_id, -1) < v.index:
                per_node[v.node_id] = v.index

    def add(
        self, node_id: int, views: list[View], covered: list[int], now_ms: int
    ) -> list[ViewGroup]:
        """Views of one (non-duplicate) report of `node_id`; returns groups closed by it."""
        cfg = self.config
        self.stats.reports += 1
        self.watermark_ms = max(self.watermark_ms, now_ms)
        wm = self.watermark_ms
        out: list[ViewGroup] = []
        self._note_arrival(node_id, covered, now_ms)
        self._note_views(views)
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
                bucket = self._open[index] = _ScanBucket(index, self.deadline_ms(index))
            bucket.reported.add(node_id)
            for v in vs:
                if v.signature in bucket.closed:
                    out.extend(self._revise(index, [v], wm))
                    continue
                per_sig = bucket.views.setdefault(v.signature, {})
                if v.node_id in per_sig:
                    self.stats.duplicate_views += 1
                    continue
                per_sig[v.node_id] = v
        out.extend(self.advance(now_ms))
        out.sort(key=lambda g: (g.index, g.signature, g.revision))
        return out

    def _revise(self, index: int, vs: list[View], wm: int) -> list[ViewGroup]:
        closed = self._closed.setdefault(index, {})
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

    def _close_group(self, bucket: _ScanBucket, sig: int, reason: str, wm: int) -> ViewGroup:
        g = make_group(
            tuple(bucket.views.pop(sig).values()),
            late=False,
            revision=0,
            closed_at=wm / 1000.0,
            reason=reason,
            period_ms=self.config.keyframe_period_ms,
        )
        bucket.closed.add(sig)
        self._closed.setdefault(bucket.index, {})[sig] = g
        self.stats.groups += 1
        if reason == "complete":
            self.stats.closed_complete += 1
        elif reason == "schedule":
            self.stats.closed_schedule += 1
        elif reason == "watermark":
            self.stats.closed_watermark += 1
        return g

    def _close(self, bucket: _ScanBucket, reason: str, wm: int) -> list[ViewGroup]:
        """Close every group of the index still open and forget the index's bucket."""
        del self._open[bucket.index]
        self._closed.setdefault(bucket.index, {})
        return [self._close_group(bucket, sig, reason, wm) for sig in sorted(bucket.views)]

    def _ready(self, bucket: _ScanBucket, sig: int, wm: int) -> tuple[str | None, int]:
        """Why the group (bucket.index, sig) can close now (None while it must wait), and the
        watermark at which it will close if nothing arrives before."""
        if not self._expected:
            return None, bucket.deadline_ms  # the node set has not settled: the watermark
        waiting = (self.contributors(bucket.index, sig) | set(bucket.views[sig])) - bucket.reported
        if not waiting:
            return "complete", wm
        due = max(self.expected_arrival_ms(n, bucket.index) for n in waiting)
        return ("schedule" if due <= wm else None), due

    def next_close_ms(self) -> int | None:
        """The earliest watermark at which `advance` would close a group open now, if no report
        came before it (its schedule or watermark deadline); None when no group is open. As
        of the last `advance` (every `add` ends with one). The shell's timer wakes then, so a
        missing report is given up when it is due, not at the next periodic tick."""
        return self._next_close

    def advance(self, now_ms: int) -> list[ViewGroup]:
        """Close the groups the schedule or the watermark allows; forget old closed ones."""
        self.watermark_ms = max(self.watermark_ms, now_ms)
        wm = self.watermark_ms
        out: list[ViewGroup] = []
        next_close: int | None = None
        for index in sorted(self._open):
            bucket = self._open[index]
            if bucket.deadline_ms <= wm:
                out.extend(self._close(bucket, "watermark", wm))
                continue
            for sig in sorted(bucket.views):
                reason, due = self._ready(bucket, sig, wm)
                if reason is not None:
                    out.append(self._close_group(bucket, sig, reason, wm))
                elif next_close is None or due < next_close:
                    next_close = due
        self._next_close = next_close
        if self.config.provisional:
            out.extend(self._provisionals(wm))
        horizon = wm - self.config.retention_ms
        stale = [i for i in self._closed if i * self.config.keyframe_period_ms < horizon]
        for i in stale:
            del self._closed[i]
        oldest = horizon // self.config.keyframe_period_ms
        for sig in list(self._last_view):
            per_node = self._last_view[sig]
            for n in [n for n, i in per_node.items() if i < oldest]:
                del per_node[n]
            if not per_node:
                del self._last_view[sig]
        return out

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
        return out


def _view(node: int, index: int, claimed_ms: int, sig: int) -> View:
    t = claimed_ms / 1000.0
    b = Block(sig, 10 + node, 20 + index % 7, 5, 5)
    return View(node, sig, index, 0, t, t + node * 1e-4, 0.001, False, (b,), t)


def _traffic(seed: int, periods: int = 150) -> list[tuple[int, int, list[View], list[int]]]:
    """(arrival ms, node, views, covered) sorted by arrival: 6 nodes, 3 robots."""
    rng = random.Random(seed)
    nodes, sigs = range(1, 7), (1, 2, 0o12)
    slot = {n: rng.randrange(20, 900) for n in nodes}
    sees = {(n, s): rng.random() < 0.5 for n in nodes for s in sigs}
    outage = range(rng.randrange(40, 90), rng.randrange(92, 100))  # every report lost
    out = []
    for j in range(periods):
        for key in sees:  # robots leave and enter a camera's view
            if rng.random() < 0.06:
                sees[key] = not sees[key]
        for n in nodes:
            if j in outage or rng.random() < 0.12:
                continue
            views = [
                _view(n, 2 * j + k, j * 1000 + k * 500 + rng.randrange(0, 12), s)
                for k in (0, 1)
                for s in sigs
                if sees[(n, s)] and rng.random() < 0.9
            ]
            covered = [2 * j, 2 * j + 1]
            arrival = (j + 1) * 1000 + slot[n] + rng.randrange(0, 60)
            r = rng.random()
            if r < 0.04:
                arrival += rng.randrange(300, 1600)  # a stall of the link
            elif r < 0.07:
                arrival += rng.randrange(2000, 14_000)  # late, or too late
            elif r < 0.08:
                covered = []  # views without a report period (no arrival)
            elif r < 0.09:
                arrival -= rng.randrange(7000, 12_000)  # claims far ahead of its arrival
            out.append((arrival, n, views, covered))
            if rng.random() < 0.03:  # delivered twice
                out.append((arrival + rng.randrange(0, 400), n, views, covered))
    out.sort(key=lambda x: x[0])
    return out


def _same(kept: Clusterer, scan: _ScanEveryGroup, a: list[ViewGroup], b: list[ViewGroup]) -> None:
    assert a == b
    assert kept.next_close_ms() == scan.next_close_ms()
    assert dataclasses.asdict(kept.stats) == dataclasses.asdict(scan.stats)
    sizes = kept.sizes()
    assert all(sizes[k] == n for k, n in scan.sizes().items())


@pytest.mark.parametrize(
    ("seed", "config"),
    [
        (1, ClusterConfig()),
        (2, ClusterConfig(provisional=True)),
        (3, ClusterConfig(arrival_outliers=0, arrival_margin_ms=150)),
        (4, ClusterConfig(provisional=True, seen_within_ms=4000, arrival_window=4)),
        (5, ClusterConfig(retention_ms=1500)),  # closed indices forgotten before deadlines
    ],
)
def test_kept_readiness_closes_what_a_scan_of_every_group_closes(
    seed: int, config: ClusterConfig
) -> None:
    rng = random.Random(seed + 100)
    kept, scan = Clusterer(config), _ScanEveryGroup(config)
    last_report: dict[int, int] = {}
    first: int | None = None
    reasons: dict[str, int] = {}

    def expected(now: int) -> frozenset[int]:  # as Pipeline._expected: active in the last 3 s
        if first is None or now - first < 3000:
            return frozenset()
        return frozenset(n for n, t in last_report.items() if now - t <= 3000)

    def step(now: int, report: tuple[int, list[View], list[int]] | None) -> None:
        kept.set_expected(expected(now))
        scan.set_expected(expected(now))
        if report is None:
            a, b = kept.advance(now), scan.advance(now)
        else:
            a, b = kept.add(report[0], *report[1:], now), scan.add(report[0], *report[1:], now)
        _same(kept, scan, a, b)
        for g in a:
            reasons[g.reason] = reasons.get(g.reason, 0) + 1

    tick = 100
    for arrival, node, views, covered in _traffic(seed):
        while True:  # the live timer: every 100 ms, and when the next group is due
            due = kept.next_close_ms()
            at = min(tick, due if due is not None and due > kept.watermark_ms else tick)
            if at >= arrival:
                break
            step(at, None)
            if at == tick:
                tick += 100
            if rng.random() < 0.05:
                step(at - rng.randrange(0, 500), None)  # a clock behind the watermark
        if first is None:
            first = arrival
        last_report[node] = arrival
        step(arrival, (node, views, covered))
    assert kept.flush() == scan.flush()
    # the traffic reached every way a group closes (else the comparison proves little)
    assert {"complete", "schedule", "watermark", "late"} <= reasons.keys(), reasons
    assert kept.stats.too_late > 0 and kept.stats.out_of_window > 0
    assert kept.stats.duplicate_views > 0
    if config.provisional:
        assert kept.stats.provisional > 0 and kept.stats.provisional_held > 0
