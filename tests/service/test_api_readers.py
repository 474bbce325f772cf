"""History reads of the API run on its own HISTORY_READERS threads (gateway/api/deps.py), so the
store never holds more read connections, each with its SQLite page cache, than that: however
many requests come at once, in however many bursts. On the code before, the reads ran on
anyio's shared pool, which grows a thread whenever none is idle as a call arrives and keeps
idle ones; each of those threads kept a connection (15 of them under bench/bench_api.py's 50
clients, about 30 MB that stayed after the load)."""

from __future__ import annotations

import asyncio
import sqlite3
import threading
from pathlib import Path

import httpx

from gateway.api.app import create_app
from gateway.api.deps import HISTORY_READERS
from gateway.io.store import Store


class CountingStore(Store):
    """A real store that notes which threads opened a read connection."""

    def __init__(self, path: Path) -> None:
        self.readers: set[threading.Thread] = set()
        self._readers_lock = threading.Lock()
        super().__init__(path)

    def _conn(self) -> sqlite3.Connection:
        if getattr(self._local, "conn", None) is None:
            with self._readers_lock:
                self.readers.add(threading.current_thread())
        return super()._conn()


class StoreOnly:
    """What the history routes use of the gateway's Runtime: its store."""

    def __init__(self, store: Store) -> None:
        self.store = store


def test_history_reads_hold_at_most_history_readers_connections(tmp_path: Path) -> None:
    store = CountingStore(tmp_path / "gateway.sqlite")
    for i in range(300):
        store.add_pose({"type": "pose", "robot": 1 + i % 3, "t": i * 0.1, "position": [0, 0, 0]})
    assert store.flush(wait=10.0)
    app = create_app(StoreOnly(store))  # type: ignore[arg-type]

    newest = [i * 0.1 for i in range(297, 147, -3)]

    async def bursts() -> list[int]:
        transport = httpx.ASGITransport(app=app)
        statuses = []
        async with httpx.AsyncClient(transport=transport, base_url="http://gw") as client:
            for burst in range(5):
                urls = [f"/api/v1/robots/{1 + k % 3}/poses?limit=50" for k in range(40)]
                urls += ["/api/v1/groups"] * 10
                answers = await asyncio.gather(*(client.get(u) for u in urls))
                statuses += [a.status_code for a in answers]
                # robot 1's newest 50 poses, newest first
                assert [p["t"] for p in answers[0].json()] == newest, burst
        return statuses

    try:
        statuses = asyncio.run(bursts())
    finally:
        store.close()
    assert statuses == [200] * 250
    assert len(store.readers) <= HISTORY_READERS
    names = sorted(t.name for t in store.readers)
    assert all(name.startswith("history-reader") for name in names), names
