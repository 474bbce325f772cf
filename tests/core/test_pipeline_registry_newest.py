"""`Registry.newest_synced` keeps the newest SYNCED last report instead of looking at every
node each time it is asked: on random reports (SYNCED or not, out of time order) and forgotten
nodes it must equal the newest one among all nodes' last reports; `seen_floor` must never be
later than any node's last message, and be the oldest one right after `silent` (fixed seeds)."""

from __future__ import annotations

import math
import random

import pytest

from gateway.core.registry import Registry


@pytest.mark.parametrize("seed", range(20))
def test_newest_synced_is_the_newest_synced_last_report(seed: int) -> None:
    rng = random.Random(seed)
    reg = Registry()
    last: dict[int, tuple[float, bool]] = {}
    t = 0.0
    for _ in range(400):
        node = rng.randint(1, 6)
        op = rng.random()
        if op < 0.1:
            reg.forget(node)
            last.pop(node, None)
        else:
            t += rng.uniform(0, 0.5)
            when = t - (rng.uniform(0, 3) if rng.random() < 0.1 else 0.0)
            reg.note(node, 0x0013A20040000000 + node, node, when)
            synced = rng.random() < 0.8
            reg.note_report(node, when, synced)
            last[node] = (when, synced)
        if rng.random() < 0.5:
            want = max((w for w, s in last.values() if s), default=None)
            assert reg.newest_synced() == want
        oldest = min((r.last_seen for r in reg.nodes.values()), default=math.inf)
        assert reg.seen_floor() <= oldest
        if rng.random() < 0.2:
            reg.silent(t, 2.0)
            assert reg.seen_floor() == oldest
