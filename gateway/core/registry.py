"""The nodes the gateway knows: addresses, last seen, counters, latest status and measurements.

A node is known by its node id (1..254, from the payloads); its 64- and 16-bit addresses
come from the frames that carried its messages (the 16-bit one changes when it rejoins).
Everything is keyed by node id, so the registry holds at most 254 entries; per node it
keeps only the newest status and the newest ranging and vision rounds. A node silent for
long is forgotten (`forget`, driven by the pipeline's `node_expiry_s`), so ids that corrupted
frames invent do not stay for good.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TypeVar

from protocol.messages import NodeStatus, RangingReport, VisionReport

__all__ = ["NodeRecord", "Registry", "RegistryStats"]

M = TypeVar("M", RangingReport, VisionReport)


@dataclass(slots=True)
class NodeRecord:
    """Mutable state of one node (owned by the Registry; copy before handing it out)."""

    node_id: int
    src64: int
    src16: int
    first_seen: float
    last_seen: float
    messages: int = 0
    reports: int = 0
    duplicates: int = 0
    statuses: int = 0
    reboots: int = 0
    reports_at_start: int = 0  # `reports` when the node was last seen to (re)start
    beacons_sent: int = 0
    beacons_delivered: int = 0
    beacons_failed: int = 0
    beacon_retries: int = 0
    last_report_synced: bool = False  # both written by Registry.note_report
    last_report_time: float | None = None
    status: NodeStatus | None = None
    ranging: dict[int, RangingReport] = field(default_factory=dict)  # part -> newest round
    vision: dict[int, VisionReport] = field(default_factory=dict)


@dataclass(slots=True)
class RegistryStats:
    frames: int = 0
    payload_errors: int = 0
    unknown_messages: int = 0
    other_frames: int = 0
    modem_status: int = 0


class Registry:
    __slots__ = ("_by64", "_newest", "_seen_floor", "_synced_at", "nodes", "stats")

    def __init__(self) -> None:
        self.nodes: dict[int, NodeRecord] = {}
        self._by64: dict[int, int] = {}
        # node id -> its last report's time if that report was SYNCED, else NaN (which is
        # never within any window); the nodes of `nodes` in the same order, so `active`
        # asks one number per node
        self._synced_at: dict[int, float] = {}
        # (time, node) of the newest value in _synced_at ((-inf, -1): none is a time), or
        # None when it must be looked for again (newest_synced)
        self._newest: tuple[float, int] | None = (-math.inf, -1)
        # no node's last message is older than this (exact after `silent`, a bound between)
        self._seen_floor = math.inf
        self.stats = RegistryStats()

    def note(self, node_id: int, src64: int, src16: int, time: float) -> bool:
        """A message from `node_id` arrived; True when the node is new."""
        rec = self.nodes.get(node_id)
        new = rec is None
        if rec is None:
            rec = self.nodes[node_id] = NodeRecord(node_id, src64, src16, time, time)
            self._synced_at[node_id] = math.nan
        rec.src64, rec.src16 = src64, src16
        rec.last_seen = max(rec.last_seen, time)
        if time < self._seen_floor:
            self._seen_floor = time
        rec.messages += 1
        self._by64[src64] = node_id
        return new

    def note_report(self, node_id: int, time: float, synced: bool) -> None:
        """A report of a known node was accepted at `time`, SYNCED or not."""
        rec = self.nodes[node_id]
        rec.last_report_synced = synced
        rec.last_report_time = time
        self._synced_at[node_id] = time if synced else math.nan
        newest = self._newest
        if newest is not None:
            if synced and time >= newest[0]:
                self._newest = (time, node_id)
            elif newest[1] == node_id:  # the newest one went back, or is no longer SYNCED
                self._newest = None

    def node_for(self, src64: int) -> int | None:
        return self._by64.get(src64)

    def addresses(self) -> list[tuple[int, int, int]]:
        """(node_id, src64, src16) of every known node, by node id."""
        return [(r.node_id, r.src64, r.src16) for _, r in sorted(self.nodes.items())]

    def active(self, now: float, within_s: float) -> frozenset[int]:
        """Nodes whose last report was SYNCED and arrived at most `within_s` ago."""
        return frozenset([n for n, t in self._synced_at.items() if now - t <= within_s])

    def newest_synced(self) -> float | None:
        """The time of the newest last report that was SYNCED (None: no node's is): `active`
        is not empty while that report is within its window."""
        newest = self._newest
        if newest is None:
            newest = (-math.inf, -1)
            for node_id, t in self._synced_at.items():
                if t >= newest[0]:  # never NaN
                    newest = (t, node_id)
            self._newest = newest
        return None if newest[0] == -math.inf else newest[0]

    def silent(self, now: float, for_s: float) -> list[int]:
        """Nodes not heard from for more than `for_s` seconds."""
        self._seen_floor = min((r.last_seen for r in self.nodes.values()), default=math.inf)
        return [n for n, r in self.nodes.items() if now - r.last_seen > for_s]

    def seen_floor(self) -> float:
        """A time no node's last message is older than (inf with no nodes): no node is
        `silent(now, for_s)` while now - for_s is not past it."""
        return self._seen_floor

    def forget(self, node_id: int) -> None:
        """Drop a node (silent too long); it is new again if it ever speaks."""
        rec = self.nodes.pop(node_id, None)
        self._synced_at.pop(node_id, None)
        if self._newest is not None and self._newest[1] == node_id:
            self._newest = None
        if rec is not None and self._by64.get(rec.src64) == node_id:
            del self._by64[rec.src64]

    def keep_measurement(self, message: RangingReport | VisionReport) -> None:
        rec = self.nodes.get(message.node_id)
        if rec is None:
            return
        if isinstance(message, RangingReport):
            _keep_round(rec.ranging, message)
        else:
            _keep_round(rec.vision, message)


def _keep_round(store: dict[int, M], message: M) -> None:
    """Keep the parts of the newest round only (a new seq replaces the old round)."""
    for part in [p for p, m in store.items() if m.seq != message.seq]:
        del store[part]
    store[message.part] = message
