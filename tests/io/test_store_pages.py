"""History pages of the SQLite store on a real file: newest first, cursors that walk every row
once (ties included), wall-clock bounds, and reads that see rows the writer has not committed
(another connection holds the write lock, as a backup or a `sqlite3` shell would)."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from gateway.io.store import Cursor, Store

WALL = 1_800_000_000.0


def _pose(robot: int, t: float, revision: int = 0) -> dict[str, Any]:
    return {"type": "pose", "robot": robot, "t": t, "index": round(t * 2), "revision": revision}


def _walk(store: Store, robot: int, limit: int, **bounds: Any) -> list[tuple[float, int]]:
    """Every page from the first, following `next`: (t, revision) of each pose in order."""
    out: list[tuple[float, int]] = []
    key = "after" if bounds.get("order") == "asc" else "before"
    cursor: Cursor | None = None
    while True:
        at: dict[str, Any] = {key: cursor} if cursor else {}
        page = store.pose_page(robot, limit=limit, **bounds, **at)
        assert len(page.bodies) <= limit
        out += [(p["t"], p["revision"]) for p in page.records()]
        if page.next is None:
            return out
        cursor = page.next


def _until_written(store: Store) -> None:
    """Wait (a bound, not a timed assertion) for the writer to have committed every row."""
    end = time.monotonic() + 30.0
    while store.stats()["queued"]:
        assert time.monotonic() < end, "the writer never caught up"
        time.sleep(0.05)


@contextmanager
def write_lock(path: Path) -> Iterator[None]:
    """Another connection holding the database's write lock."""
    other = sqlite3.connect(path, isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    try:
        yield
    finally:
        other.execute("ROLLBACK")
        other.close()


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    s = Store(tmp_path / "g.sqlite3", wall_clock=lambda: WALL)
    yield s
    s.close()


def test_pages_walk_every_pose_once_newest_first_with_ties(store: Store) -> None:
    added = []
    for i in range(23):
        t = (i // 2) * 0.5  # two poses at each t: the first and a revision of it
        store.add_pose(_pose(1, t, revision=i % 2))
        store.add_pose(_pose(2, t, revision=i % 2))  # another robot, never in robot 1's pages
        added.append((t, i % 2))
    assert store.flush(wait=10.0)
    newest_first = sorted(added, reverse=True)
    for limit in (1, 2, 5, 23, 100):
        assert _walk(store, 1, limit) == newest_first
        assert _walk(store, 1, limit, order="asc") == sorted(added)
    # a window: since/until of the run, the same walk inside it
    assert _walk(store, 1, 3, since=1.0, until=3.0) == [
        p for p in newest_first if 1.0 <= p[0] <= 3.0
    ]


def test_a_full_last_page_says_no_next(store: Store) -> None:
    for i in range(4):
        store.add_pose(_pose(1, i * 0.5))
    first = store.pose_page(1, limit=2)
    assert first.next is not None and str(first.next) == f"{WALL + 1.0!r}_{store.run * 2**32 + 3}"
    last = store.pose_page(1, limit=2, before=first.next)
    assert [p["t"] for p in last.records()] == [0.5, 0.0] and last.next is None


def test_wall_clock_bounds_cross_runs_and_pages_follow_them(tmp_path: Path) -> None:
    path = tmp_path / "g.sqlite3"
    wall = [WALL]
    first = Store(path, wall_clock=lambda: wall[0])
    for i in range(6):
        first.add_pose(_pose(1, i * 1.0))  # t_wall WALL + 0 .. 5
    first.close()
    wall[0] = WALL + 100.0
    second = Store(path, wall_clock=lambda: wall[0])
    for i in range(3):
        second.add_pose(_pose(1, i * 1.0))  # t_wall WALL + 100 .. 102
    assert second.poses(1) == second.poses(1, run=second.run)  # no bound: this run only
    assert [p["t_wall"] - WALL for p in second.poses(1)] == [102.0, 101.0, 100.0]
    bounds = {"since_wall": WALL + 3.0, "until_wall": WALL + 101.0}
    got = [(p["run"], p["t"]) for p in second.poses(1, **bounds)]
    assert got == [(second.run, 1.0), (second.run, 0.0)] + [(first.run, t) for t in (5.0, 4.0, 3.0)]
    assert [p[0] for p in _walk(second, 1, 1, **bounds)] == [1.0, 0.0, 5.0, 4.0, 3.0]
    # t bounds with wall bounds: one run, both apply
    assert [p["t"] for p in second.poses(1, run=first.run, since=1.0, until_wall=WALL + 2.0)] == [
        2.0,
        1.0,
    ]
    second.close()


def test_reads_see_rows_the_writer_could_not_commit(tmp_path: Path) -> None:
    path = tmp_path / "g.sqlite3"
    store = Store(path, wall_clock=lambda: WALL)
    for i in range(5):
        store.add_pose(_pose(1, i * 0.5))
    store.add_group({"type": "group", "robot": 1, "t": 0.0, "views": []})
    assert store.flush(wait=10.0)
    with write_lock(path):
        for i in range(5, 10):
            store.add_pose(_pose(1, i * 0.5))
        store.add_group({"type": "group", "robot": 1, "t": 2.5, "views": []})
        store.put_document("nodemap", {"nodes": [1]}, updated=1.0)
        assert not store.flush(wait=2.0)  # the commit failed on the lock: rows are pending
        assert store.stats()["queued"] == 7 and store.stats()["write_failures"] > 0
        # on disk and pending, merged: every pose once, newest first, across both
        assert [p["t"] for p in store.poses(1)] == [i * 0.5 for i in reversed(range(10))]
        assert _walk(store, 1, 3) == [(i * 0.5, 0) for i in reversed(range(10))]
        assert [g["t"] for g in store.groups(1)] == [0.0, 2.5]
        assert store.document("nodemap") == {"nodes": [1]}
    _until_written(store)  # the writer retries and commits
    assert [p["t"] for p in store.poses(1)] == [i * 0.5 for i in reversed(range(10))]
    assert [g["t"] for g in store.groups(1)] == [0.0, 2.5]
    assert store.count("poses") == 10 and store.document("nodemap") == {"nodes": [1]}
    store.close()


def test_stored_bodies_carry_no_nan_and_old_ones_are_cleaned(tmp_path: Path) -> None:
    path = tmp_path / "g.sqlite3"
    store = Store(path, wall_clock=lambda: WALL)
    store.add_pose({**_pose(1, 0.0), "reproj_rms_px": float("nan")})
    assert store.flush(wait=10.0)
    with sqlite3.connect(path) as conn:  # as an older version wrote it
        conn.execute(
            "INSERT INTO poses (id, run, robot, t, t_wall, body) VALUES (?, ?, 1, 0.5, ?, ?)",
            (store.run * 2**32 + 99, store.run, WALL + 0.5, '{"t": 0.5, "x": NaN}'),
        )
    page = store.pose_page(1)
    assert page.bodies == ['{"t":0.5,"x":null}', page.bodies[1]]
    assert '"reproj_rms_px":null' in page.bodies[1] and "NaN" not in page.bodies[1]
    store.close()


@pytest.mark.parametrize("text", ["", "12", "12_", "_5", "x_5", "nan_5", "inf_5", "1.5_0", "1.5_x"])
def test_a_malformed_cursor_is_one_sentence(text: str) -> None:
    with pytest.raises(ValueError, match="is not a cursor"):
        Cursor.parse(text)


def test_a_cursor_reads_back_exactly() -> None:
    c = Cursor(1_800_000_000.123456, 7_730_941_132_801)
    assert Cursor.parse(str(c)) == c
