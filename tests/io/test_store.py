"""The SQLite store, on a real file: runs, queries, retention, migration, the writer thread."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from gateway.config import RetentionSettings
from gateway.io.store import Store, StoreError


def _pose(robot: int, t: float, x: float) -> dict[str, object]:
    return {"type": "pose", "robot": robot, "t": t, "index": int(t * 2), "position": [x, 0.5, 0.3]}


def test_poses_are_queryable_by_robot_and_time(tmp_path: Path) -> None:
    store = Store(tmp_path / "g.sqlite3")
    for i in range(10):
        store.add_pose(_pose(1, i * 0.5, float(i)))
    store.add_pose(_pose(2, 1.0, 9.0))
    assert store.flush(wait=10.0)
    assert store.robots() == [1, 2]
    latest = store.latest_pose(1)
    assert latest == {**_pose(1, 4.5, 9.0), "run": store.run, "t_wall": latest and latest["t_wall"]}
    assert [p["t"] for p in store.poses(1, since=1.0, until=2.0)] == [2.0, 1.5, 1.0]
    assert [p["t"] for p in store.poses(1, since=1.0, until=2.0, order="asc")] == [1.0, 1.5, 2.0]
    assert [p["t"] for p in store.poses(1, limit=3)] == [4.5, 4.0, 3.5]
    assert store.latest_pose(3) is None
    assert store.stats()["written"] == 11 and store.stats()["queued"] == 0
    store.close()


def test_every_row_carries_its_run_and_wall_time(tmp_path: Path) -> None:
    wall = [1_800_000_000.0]
    store = Store(tmp_path / "g.sqlite3", wall_clock=lambda: wall[0])
    pose, group = _pose(1, 2.5, 1.0), {"type": "group", "robot": 1, "t": 2.5, "views": []}
    store.add_pose(pose)
    store.add_group(group)
    # stamped in place: what the service publishes after storing carries them too
    assert pose["run"] == group["run"] == store.run
    assert pose["t_wall"] == group["t_wall"] == 1_800_000_002.5
    store.close()
    with sqlite3.connect(tmp_path / "g.sqlite3") as conn:
        rows = conn.execute("SELECT run, t_wall, body FROM groups").fetchall()
        runs = conn.execute("SELECT id, started_utc FROM runs").fetchall()
    assert rows == [(store.run, 1_800_000_002.5, json.dumps(group, separators=(",", ":")))]
    assert runs == [(store.run, "2027-01-15T08:00:00+00:00")]


def test_a_new_run_has_no_latest_pose_and_history_stays_apart(tmp_path: Path) -> None:
    path = tmp_path / "g.sqlite3"
    wall = [1_800_000_000.0]
    first = Store(path, wall_clock=lambda: wall[0])
    for i in range(20):  # a long first run: t up to 9.5 s
        first.add_pose(_pose(1, i * 0.5, float(i)))
    first.add_group({"type": "group", "robot": 1, "t": 1.0, "views": []})
    first.close()
    wall[0] += 60.0
    second = Store(path, wall_clock=lambda: wall[0])
    assert second.run == first.run + 1
    assert second.latest_pose(1) is None and second.robots() == []
    assert second.poses(1) == [] and second.poses(1, since=0.0, until=5.0) == []
    second.add_pose(_pose(1, 0.5, 100.0))  # t of the new run is below the old run's last t
    latest = second.latest_pose(1)
    assert latest is not None and latest["position"][0] == 100.0 and latest["run"] == second.run
    assert [p["t"] for p in second.poses(1, run=first.run, since=9.0)] == [9.5, 9.0]
    # wall-clock bounds reach across runs, in wall-clock order
    across = second.poses(1, since_wall=1_800_000_009.0, until_wall=1_800_000_061.0, order="asc")
    assert [(p["run"], p["t"]) for p in across] == [
        (first.run, 9.0),
        (first.run, 9.5),
        (second.run, 0.5),
    ]
    assert [r["run"] for r in second.runs()] == [first.run, second.run]
    first_groups = second.groups(1, run=first.run)
    assert second.groups() == [] and [g["t"] for g in first_groups] == [1.0]
    assert second.count("poses") == 21 and second.count("poses", run=second.run) == 1
    second.close()


def test_rows_committed_by_the_writer_survive_an_unclosed_store(tmp_path: Path) -> None:
    path = tmp_path / "g.sqlite3"
    store = Store(path)
    store.add_pose(_pose(1, 0.0, 1.0))
    assert store.flush(wait=10.0)
    # Another connection (another process would see the same) reads what was committed.
    rows = sqlite3.connect(path).execute("SELECT COUNT(*) FROM poses").fetchone()
    assert rows == (1,)
    store.close()


def test_documents_are_replaced(tmp_path: Path) -> None:
    store = Store(tmp_path / "g.sqlite3")
    store.put_document("nodemap", {"frame": "relative", "nodes": [1]}, updated=2.0)
    store.put_document("nodemap", {"frame": "relative", "nodes": []}, updated=3.0)
    assert store.document("nodemap") == {"frame": "relative", "nodes": []}
    assert store.count("documents") == 1
    store.close()
    again = Store(tmp_path / "g.sqlite3")
    assert again.document("nodemap") == {"frame": "relative", "nodes": []}
    again.close()


def test_a_file_from_before_runs_is_migrated(tmp_path: Path) -> None:
    path = tmp_path / "old.sqlite3"
    with sqlite3.connect(path) as conn:
        conn.executescript(
            "CREATE TABLE poses (id INTEGER PRIMARY KEY, robot INTEGER NOT NULL, t REAL NOT NULL,"
            " body TEXT NOT NULL);"
            "CREATE INDEX poses_robot_t ON poses (robot, t);"
            "CREATE TABLE nodes (node INTEGER PRIMARY KEY, updated REAL NOT NULL, body TEXT);"
        )
        conn.execute("INSERT INTO poses (robot, t, body) VALUES (1, 99.0, ?)", ('{"t": 99.0}',))
    store = Store(path)
    assert store.latest_pose(1) is None  # the old rows are run 0, never current
    assert store.poses(1, run=0) == [{"t": 99.0}]
    store.close()
    with sqlite3.connect(path) as conn:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert "nodes" not in tables  # never written by anyone: dropped


def test_retention_deletes_by_age_then_by_size(tmp_path: Path) -> None:
    path = tmp_path / "g.sqlite3"
    wall = [1_800_000_000.0]
    old = Store(path, wall_clock=lambda: wall[0])
    for i in range(3000):
        old.add_pose(_pose(1, i * 0.5, float(i)))
    old.close()
    wall[0] += 10 * 86400.0  # ten days later: the rows are 10 days old (t_wall = start + t)
    keep = Store(path, retention=RetentionSettings(max_age_days=5.0), wall_clock=lambda: wall[0])
    keep.add_pose(_pose(1, 0.0, 0.0))
    assert keep.flush(wait=10.0)
    assert keep.count("poses") == 1 and keep.stats()["pruned_rows"] == 3000
    keep.close()

    small = RetentionSettings(max_size_mb=0.6)
    filler = Store(path, wall_clock=lambda: wall[0])
    for i in range(3000):
        filler.add_pose({**_pose(2, i * 0.5, float(i)), "pad": "x" * 200})
    filler.close()
    sized = Store(path, retention=small, wall_clock=lambda: wall[0])
    sized.add_pose(_pose(3, 0.0, 0.0))
    assert sized.flush(wait=10.0)  # the writer prunes at open, before its first commit
    with sqlite3.connect(path) as conn:
        pages = conn.execute("PRAGMA page_count").fetchone()[0]
        free = conn.execute("PRAGMA freelist_count").fetchone()[0]
        size = conn.execute("PRAGMA page_size").fetchone()[0]
        newest = conn.execute("SELECT MAX(t) FROM poses WHERE robot = 2").fetchone()[0]
    assert (pages - free) * size <= 0.6e6
    assert 0 < sized.count("poses") < 3001 and newest == 1499.5  # the oldest went first
    sized.close()


def test_a_missing_or_read_only_folder_is_one_sentence(tmp_path: Path) -> None:
    with pytest.raises(StoreError) as missing:
        Store(tmp_path / "nowhere" / "g.sqlite3")
    assert str(missing.value) == (
        f"database {tmp_path}/nowhere/g.sqlite3: the folder {tmp_path}/nowhere does not exist"
    )
    bad = tmp_path / "junk.sqlite3"
    bad.write_bytes(b"this is no database, just text " * 40)
    with pytest.raises(StoreError, match=r"junk.sqlite3: cannot be used as a SQLite database"):
        Store(bad)
