"""The SQLite store, on a real file."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from gateway.io.store import Store


def _pose(robot: int, t: float, x: float) -> dict[str, object]:
    return {"type": "pose", "robot": robot, "t": t, "index": int(t * 2), "position": [x, 0.5, 0.3]}


def test_poses_are_queryable_by_robot_and_time(tmp_path: Path) -> None:
    store = Store(tmp_path / "g.sqlite3")
    for i in range(10):
        store.add_pose(_pose(1, i * 0.5, float(i)))
    store.add_pose(_pose(2, 1.0, 9.0))
    assert store.flush() == 11
    assert store.robots() == [1, 2]
    assert store.latest_pose(1) == _pose(1, 4.5, 9.0)
    assert [p["t"] for p in store.poses(1, since=1.0, until=2.0)] == [1.0, 1.5, 2.0]
    assert len(store.poses(1, limit=3)) == 3
    assert store.latest_pose(3) is None


def test_flushed_rows_survive_an_unclosed_store(tmp_path: Path) -> None:
    path = tmp_path / "g.sqlite3"
    store = Store(path)
    store.add_pose(_pose(1, 0.0, 1.0))
    store.flush()
    store.add_pose(_pose(1, 0.5, 2.0))  # not flushed: not promised to be on disk
    # Another connection (another process would see the same) reads what was committed.
    rows = sqlite3.connect(path).execute("SELECT COUNT(*) FROM poses").fetchone()
    assert rows == (1,)


def test_nodes_and_documents_are_replaced(tmp_path: Path) -> None:
    store = Store(tmp_path / "g.sqlite3")
    store.put_node({"node": 3, "reports": 1}, updated=1.0)
    store.put_node({"node": 3, "reports": 2}, updated=2.0)
    store.put_node({"node": 1, "reports": 5}, updated=2.0)
    store.put_document("nodemap", {"frame": "relative", "nodes": []}, updated=3.0)
    store.flush()
    assert store.nodes() == [{"node": 1, "reports": 5}, {"node": 3, "reports": 2}]
    assert store.node(3) == {"node": 3, "reports": 2}
    assert store.document("nodemap") == {"frame": "relative", "nodes": []}
    assert store.count("nodes") == 2
    store.close()
    assert Store(tmp_path / "g.sqlite3").count("nodes") == 2
