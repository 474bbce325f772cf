"""The discrete-event core: a time-ordered queue of callbacks in integer microseconds.

Ties are broken by insertion order, so a run is a pure function of its inputs and seeds: the
same events scheduled in the same order fire in the same order, in fast mode and in real time.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from typing import Any


class Sim:
    __slots__ = ("_heap", "_seq", "now_us")

    def __init__(self) -> None:
        self._heap: list[tuple[int, int, Callable[..., None], tuple[Any, ...]]] = []
        self._seq = 0
        self.now_us = 0

    def at(self, t_us: int, fn: Callable[..., None], *args: Any) -> None:
        """Run fn(*args) at t_us (never in the past: a late event runs now)."""
        self._seq += 1
        heapq.heappush(self._heap, (max(t_us, self.now_us), self._seq, fn, args))

    def next_time(self) -> int | None:
        return self._heap[0][0] if self._heap else None

    def run_until(self, t_us: int) -> None:
        heap = self._heap
        while heap and heap[0][0] <= t_us:
            t, _, fn, args = heapq.heappop(heap)
            self.now_us = t
            fn(*args)
        self.now_us = max(self.now_us, t_us)
