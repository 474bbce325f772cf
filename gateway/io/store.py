"""SQLite store of what the gateway produced: poses, view groups, nodes and the node map.

One file, WAL journal, one writer (the service's event loop) and any number of readers
(API requests run in a thread pool, each with its own connection). Rows are the same JSON
objects the JSON-lines outputs carry, so the API, the store and `replay --out` agree.
Writes are committed in batches by `flush()` (the service flushes every 0.5 s and on
shutdown), so an accepted pose is on disk within a second and survives a crash of the
process after that.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS poses (
    id INTEGER PRIMARY KEY,
    robot INTEGER NOT NULL,
    t REAL NOT NULL,
    body TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS poses_robot_t ON poses (robot, t);
CREATE TABLE IF NOT EXISTS groups (
    id INTEGER PRIMARY KEY,
    robot INTEGER NOT NULL,
    t REAL NOT NULL,
    body TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS nodes (
    node INTEGER PRIMARY KEY,
    updated REAL NOT NULL,
    body TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS documents (
    name TEXT PRIMARY KEY,
    updated REAL NOT NULL,
    body TEXT NOT NULL
);
"""


class Store:
    """Results on disk. Thread-safe: one connection per thread."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._local = threading.local()
        self._pending = 0
        conn = self._conn()
        conn.execute("PRAGMA journal_mode=WAL")
        conn.executescript(SCHEMA)
        conn.commit()

    def _conn(self) -> sqlite3.Connection:
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=10.0)
            conn.execute("PRAGMA synchronous=NORMAL")
            self._local.conn = conn
        return conn

    # --- writes (one writer thread) ----------------------------------------------------
    def add_pose(self, pose: dict[str, Any]) -> None:
        self._conn().execute(
            "INSERT INTO poses (robot, t, body) VALUES (?, ?, ?)",
            (int(pose["robot"]), float(pose["t"]), json.dumps(pose, sort_keys=True)),
        )
        self._pending += 1

    def add_group(self, group: dict[str, Any]) -> None:
        self._conn().execute(
            "INSERT INTO groups (robot, t, body) VALUES (?, ?, ?)",
            (int(group["robot"]), float(group["t"]), json.dumps(group, sort_keys=True)),
        )
        self._pending += 1

    def put_node(self, node: dict[str, Any], updated: float) -> None:
        self._conn().execute(
            "INSERT INTO nodes (node, updated, body) VALUES (?, ?, ?) "
            "ON CONFLICT (node) DO UPDATE SET updated = excluded.updated, body = excluded.body",
            (int(node["node"]), updated, json.dumps(node, sort_keys=True)),
        )
        self._pending += 1

    def put_document(self, name: str, body: dict[str, Any], updated: float) -> None:
        """A named JSON document (the node map, the camera set), replaced as a whole."""
        self._conn().execute(
            "INSERT INTO documents (name, updated, body) VALUES (?, ?, ?) "
            "ON CONFLICT (name) DO UPDATE SET updated = excluded.updated, body = excluded.body",
            (name, updated, json.dumps(body, sort_keys=True)),
        )
        self._pending += 1

    def flush(self) -> int:
        """Commit pending writes; returns how many were committed."""
        n = self._pending
        self._conn().commit()
        self._pending = 0
        return n

    def close(self) -> None:
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.commit()
            conn.close()
            self._local.conn = None

    # --- reads ----------------------------------------------------------------------------
    def robots(self) -> list[int]:
        rows = self._conn().execute("SELECT DISTINCT robot FROM poses ORDER BY robot")
        return [int(r[0]) for r in rows]

    def latest_pose(self, robot: int) -> dict[str, Any] | None:
        row = (
            self._conn()
            .execute(
                "SELECT body FROM poses WHERE robot = ? ORDER BY t DESC, id DESC LIMIT 1", (robot,)
            )
            .fetchone()
        )
        return json.loads(row[0]) if row else None

    def poses(
        self, robot: int, since: float | None = None, until: float | None = None, limit: int = 1000
    ) -> list[dict[str, Any]]:
        sql = "SELECT body FROM poses WHERE robot = ?"
        args: list[Any] = [robot]
        if since is not None:
            sql += " AND t >= ?"
            args.append(since)
        if until is not None:
            sql += " AND t <= ?"
            args.append(until)
        sql += " ORDER BY t, id LIMIT ?"
        args.append(limit)
        return _bodies(self._conn().execute(sql, args))

    def groups(
        self, robot: int | None = None, since: float | None = None, limit: int = 1000
    ) -> list[dict[str, Any]]:
        """Closed groups in time order, of one robot (signature) or all, from `since` (s)."""
        sql, args = "SELECT body FROM groups WHERE 1", list[Any]()
        if robot is not None:
            sql, args = sql + " AND robot = ?", [*args, robot]
        if since is not None:
            sql, args = sql + " AND t >= ?", [*args, since]
        return _bodies(self._conn().execute(sql + " ORDER BY t, id LIMIT ?", [*args, limit]))

    def nodes(self) -> list[dict[str, Any]]:
        return _bodies(self._conn().execute("SELECT body FROM nodes ORDER BY node"))

    def node(self, node: int) -> dict[str, Any] | None:
        row = self._conn().execute("SELECT body FROM nodes WHERE node = ?", (node,)).fetchone()
        return json.loads(row[0]) if row else None

    def document(self, name: str) -> dict[str, Any] | None:
        row = self._conn().execute("SELECT body FROM documents WHERE name = ?", (name,)).fetchone()
        return json.loads(row[0]) if row else None

    def count(self, table: str) -> int:
        if table not in ("poses", "groups", "nodes", "documents"):
            raise ValueError(f"no table {table!r}")
        return int(self._conn().execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])


def _bodies(rows: Iterable[tuple[str]]) -> list[dict[str, Any]]:
    return [json.loads(r[0]) for r in rows]
