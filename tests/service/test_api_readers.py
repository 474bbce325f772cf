"""The store's read connections are a pool of at most READ_CONNECTIONS shared by every thread
that reads (gateway/io/store.py), so bursts of history requests, which the web server runs on
however many threads its pool has grown to, never leave more connections (each with its SQLite
page cache) than that. On the code before, every reading thread kept a connection of its own:
34 of them after these bursts, about 2 MB each, still there after the load."""

from __future__ import annotations

import asyncio
import sqlite3
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

from gateway.api.app import create_app
from gateway.io.store import READ_CONNECTIONS, Store


class CountingStore(Store):
    """A real store that counts the read connections it opens, and the threads that read."""

    def __init__(self, path: Path) -> None:
        self.opened = 0
        self.threads: set[int] = set()
        self._count_lock = threading.Lock()
        super().__init__(path)

    def _open_reader(self) -> sqlite3.Connection:
        with self._count_lock:
            self.opened += 1
        return super()._open_reader()

    def _take_reader(self) -> sqlite3.Connection:
        with self._count_lock:
            self.threads.add(threading.get_ident())
        return super()._take_reader()


class StoreOnly:
    """What the history routes use of the gateway's Runtime: its store."""

    def __init__(self, store: Store) -> None:
        self.store = store


def _filled(path: Path) -> CountingStore:
    store = CountingStore(path)
    for i in range(300):
        store.add_pose({"type": "pose", "robot": 1 + i % 3, "t": i * 0.1, "position": [0, 0, 0]})
    assert store.flush(wait=10.0)
    return store


def test_bursts_of_history_requests_open_at_most_read_connections(tmp_path: Path) -> None:
    store = _filled(tmp_path / "gateway.sqlite")
    app = create_app(StoreOnly(store))  # type: ignore[arg-type]
    newest = [round(i * 0.1, 6) for i in range(297, 147, -3)]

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
                assert [round(p["t"], 6) for p in answers[0].json()] == newest, burst
        return statuses

    try:
        statuses = asyncio.run(bursts())
    finally:
        store.close()
    assert statuses == [200] * 250
    assert len(store.threads) > READ_CONNECTIONS  # the reads did come from many threads
    assert store.opened <= READ_CONNECTIONS


def test_reads_from_many_threads_at_once_share_the_pool_and_see_every_row(tmp_path: Path) -> None:
    store = _filled(tmp_path / "gateway.sqlite")
    try:
        with ThreadPoolExecutor(16) as pool:
            pages = list(pool.map(lambda k: store.poses(1 + k % 3, limit=1000), range(64)))
    finally:
        store.close()
    assert [len(p) for p in pages] == [100] * 64
    assert len(store.threads) > READ_CONNECTIONS
    assert store.opened <= READ_CONNECTIONS
