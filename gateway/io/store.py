"""SQLite store of what the gateway produced: poses and view groups by run, and named documents.

Runs. Gateway time `t` restarts at 0 on every start, so every opening of the store for writing
is a new run: a row of `runs` (id, start in UTC). Each pose and group added is stamped in place
with `run` (that id) and `t_wall` (its instant in UTC seconds since 1970: the run's start plus
`t`; the service opens the store at its gateway time 0, a few milliseconds off at most), so the
record the service publishes next carries them too. "Latest" is the current run's newest by `t`:
after a restart (even after `kill -9`) no pose of an earlier run is ever current. History:
`poses(robot, since, until)` bounds are gateway time of one run (the current one unless `run=`
says), `since_wall`/`until_wall` are UTC bounds that reach across runs.

Writes never block the caller and never raise for I/O. `add_pose`, `add_group` and
`put_document` put the row on a bounded queue (`queue_max`); one writer thread commits them in
batches, at once when `flush()` asks, else every COMMIT_S. A failed commit (disk full,
SQLITE_BUSY while another process holds the write lock, an I/O error) is rolled back, counted
and retried every RETRY_S with the same rows, so nothing accepted is lost and writing resumes
by itself within RETRY_S of the cause going away. While the queue is full (a long outage) new
rows are refused and counted (`dropped_queue_full`); accepted ones are kept. `stats()` says all
of it for the health view. A `kill -9` loses what was not yet committed: at most COMMIT_S of
rows while the disk is healthy.

Reads use one connection per thread. A read first waits (at most READ_WAIT_S) for the writer
to commit what was accepted before it, so a caller reads its own writes while the writer is
healthy; while writes are failing it answers at once from what is on disk. `latest_pose` and
`robots` answer from memory, so they stay current through a disk outage.

Retention: every PRUNE_S the writer deletes poses and groups older than `max_age_days`, then
the oldest ones until the rows use at most `max_size_mb` (gateway.config.RetentionSettings;
defaults 30 days and 1024 MB). Freed pages are reused by SQLite; the file is never shrunk
(`VACUUM` it offline to give the space back). Documents and the runs table are kept.

A database whose folder is missing, read-only or not SQLite raises `StoreError` at open: one
sentence naming the path (the CLI exits 2 with it).

Not covered: several gateways writing one file (each would start its own runs; rows stay apart
but "latest" is per process).
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import itertools
import json
import logging
import operator
import os
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from gateway import __version__
from gateway.config import RetentionSettings

log = logging.getLogger("wmsn.store")

COMMIT_S = 0.5  # the writer commits at least this often while rows wait
RETRY_S = 1.0  # wait after a failed commit before trying the same rows again
READ_WAIT_S = 1.0  # longest a read waits for the writer to commit earlier rows
PRUNE_S = 60.0  # retention runs this often
BUSY_TIMEOUT_S = 0.5  # the writer's SQLite busy timeout: then it counts a failure and retries
BATCH_MAX = 5000  # rows per transaction
QUEUE_MAX = 200_000  # rows accepted and not yet committed (about 100 MB of pose JSON)
PRUNE_ROWS = 500  # rows deleted per statement while pruning

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY,
    started_utc TEXT NOT NULL,
    started_wall REAL NOT NULL,
    version TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS poses (
    id INTEGER PRIMARY KEY,
    robot INTEGER NOT NULL,
    t REAL NOT NULL,
    body TEXT NOT NULL,
    run INTEGER NOT NULL DEFAULT 0,
    t_wall REAL
);
CREATE TABLE IF NOT EXISTS groups (
    id INTEGER PRIMARY KEY,
    robot INTEGER NOT NULL,
    t REAL NOT NULL,
    body TEXT NOT NULL,
    run INTEGER NOT NULL DEFAULT 0,
    t_wall REAL
);
CREATE TABLE IF NOT EXISTS documents (
    name TEXT PRIMARY KEY,
    updated REAL NOT NULL,
    body TEXT NOT NULL
);
"""
# After the columns exist (a file written before runs were recorded gets them, its rows run 0).
INDEXES = """
CREATE INDEX IF NOT EXISTS poses_run_robot_t ON poses (run, robot, t);
CREATE INDEX IF NOT EXISTS poses_robot_wall ON poses (robot, t_wall);
CREATE INDEX IF NOT EXISTS poses_wall ON poses (t_wall);
CREATE INDEX IF NOT EXISTS groups_wall ON groups (t_wall);
DROP INDEX IF EXISTS poses_robot_t;
DROP TABLE IF EXISTS nodes;
"""
TABLES = ("poses", "groups", "documents", "runs")

_Row = tuple[str, tuple[Any, ...]]  # SQL, parameters


class StoreError(OSError):
    """The database cannot be opened or created: `filename` is the path, `strerror` why."""

    def __init__(self, path: Path, reason: str, code: int = errno.EIO) -> None:
        super().__init__(code, reason, str(path))

    def __str__(self) -> str:
        return f"database {self.filename}: {self.strerror}"


class Store:
    """Results on disk; see the module docstring. Thread-safe."""

    def __init__(
        self,
        path: Path | str,
        *,
        retention: RetentionSettings | None = None,
        queue_max: int = QUEUE_MAX,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.path = Path(path)
        self.retention = retention or RetentionSettings()
        self._wall = wall_clock
        self._local = threading.local()
        self._lock = threading.Lock()
        self._committed_cv = threading.Condition(self._lock)
        self._queue: queue.Queue[_Row | None] = queue.Queue(maxsize=queue_max)
        self._flush_now = threading.Event()
        self._latest: dict[int, dict[str, Any]] = {}
        self._accepted = 0
        self._committed = 0
        self._failing_since: float | None = None
        self.counters = {
            "accepted": 0,
            "written": 0,
            "commits": 0,
            "write_failures": 0,
            "dropped_queue_full": 0,
            "lost_at_close": 0,
            "pruned_rows": 0,
        }
        self.last_error: str | None = None
        self.started_wall = self._wall()
        self.started_utc = datetime.fromtimestamp(self.started_wall, UTC).isoformat()
        writer, self.run = self._open()
        self._closed = False
        self._thread = threading.Thread(
            target=self._write_loop, args=(writer,), name="store-writer", daemon=True
        )
        self._thread.start()
        atexit.register(self.close)

    # --- opening --------------------------------------------------------------------------
    def _open(self) -> tuple[sqlite3.Connection, int]:
        """The writer's connection, schema in place, and this run's id; StoreError for a path
        that cannot work (waits up to 30 s for another process's write lock)."""
        folder = self.path.parent
        if not folder.is_dir():
            raise StoreError(self.path, f"the folder {folder} does not exist", errno.ENOENT)
        if not os.access(folder, os.W_OK) or (
            self.path.exists() and not os.access(self.path, os.W_OK)
        ):
            where = self.path if self.path.exists() else folder
            raise StoreError(self.path, f"{where} is read-only", errno.EROFS)
        try:
            conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, check_same_thread=False)
            conn.execute("PRAGMA busy_timeout = 30000")  # waits at open only; reset below
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.executescript(SCHEMA)
            for table in ("poses", "groups"):
                have = {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
                if "run" not in have:
                    conn.execute(f"ALTER TABLE {table} ADD COLUMN run INTEGER NOT NULL DEFAULT 0")
                if "t_wall" not in have:
                    conn.execute(f"ALTER TABLE {table} ADD COLUMN t_wall REAL")
            conn.executescript(INDEXES)
            cur = conn.execute(
                "INSERT INTO runs (started_utc, started_wall, version) VALUES (?, ?, ?)",
                (self.started_utc, self.started_wall, __version__),
            )
            conn.commit()
            conn.execute(f"PRAGMA busy_timeout = {round(BUSY_TIMEOUT_S * 1000)}")
        except sqlite3.OperationalError as exc:
            raise StoreError(self.path, f"cannot be opened for writing ({exc})") from None
        except sqlite3.DatabaseError as exc:
            raise StoreError(self.path, f"cannot be used as a SQLite database ({exc})") from None
        return conn, int(cur.lastrowid or 0)

    def _conn(self) -> sqlite3.Connection:
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=5.0)
            self._local.conn = conn
        return conn

    # --- writes ---------------------------------------------------------------------------
    def add_pose(self, pose: dict[str, Any]) -> bool:
        """Stamp `pose` with run and t_wall and queue it; False when the queue is full."""
        robot, t = int(pose["robot"]), float(pose["t"])
        self._stamp(pose, t)
        with self._lock:
            old = self._latest.get(robot)
            if old is None or t >= float(old["t"]):
                self._latest[robot] = pose
        return self._put(
            "INSERT INTO poses (run, robot, t, t_wall, body) VALUES (?, ?, ?, ?, ?)",
            (self.run, robot, t, pose["t_wall"], json.dumps(pose, sort_keys=True)),
        )

    def add_group(self, group: dict[str, Any]) -> bool:
        """Stamp `group` with run and t_wall and queue it; False when the queue is full."""
        robot, t = int(group["robot"]), float(group["t"])
        self._stamp(group, t)
        return self._put(
            "INSERT INTO groups (run, robot, t, t_wall, body) VALUES (?, ?, ?, ?, ?)",
            (self.run, robot, t, group["t_wall"], json.dumps(group, sort_keys=True)),
        )

    def put_document(self, name: str, body: dict[str, Any], updated: float) -> bool:
        """A named JSON document (the node map, the camera set), replaced as a whole."""
        return self._put(
            "INSERT INTO documents (name, updated, body) VALUES (?, ?, ?) "
            "ON CONFLICT (name) DO UPDATE SET updated = excluded.updated, body = excluded.body",
            (name, updated, json.dumps(body, sort_keys=True)),
        )

    def _stamp(self, record: dict[str, Any], t: float) -> None:
        record["run"] = self.run
        record["t_wall"] = round(self.started_wall + t, 6)

    def _put(self, sql: str, args: tuple[Any, ...]) -> bool:
        if self._closed:
            raise ValueError(f"store {self.path} is closed")
        try:
            self._queue.put_nowait((sql, args))
        except queue.Full:
            with self._lock:
                self.counters["dropped_queue_full"] += 1
                first = self.counters["dropped_queue_full"] == 1
            if first:
                log.error("store %s: write queue full, new rows are dropped", self.path)
            return False
        with self._lock:
            self._accepted += 1
            self.counters["accepted"] += 1
        return True

    def flush(self, wait: float = 0.0) -> bool:
        """Ask the writer to commit everything accepted so far. Returns at once unless `wait`
        (seconds) is given; True when all of it is committed."""
        with self._lock:
            target = self._accepted
        self._flush_now.set()
        return self._wait_committed(target, wait)

    def _wait_committed(self, target: int, timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._committed_cv:
            while self._committed < target:
                left = end - time.monotonic()
                if left <= 0 or self._failing_since is not None or not self._thread.is_alive():
                    return False
                self._committed_cv.wait(left)
            return True

    def close(self, timeout: float = 5.0) -> int:
        """Commit what is queued (trying for up to `timeout` s), stop the writer, close.
        Returns how many accepted rows could not be written (also logged and counted)."""
        if self._closed:
            return 0
        self._closed = True
        atexit.unregister(self.close)
        self._flush_now.set()
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=timeout)  # the writer stops when it gets here
        self._thread.join(timeout)
        with self._lock:
            lost = self._accepted - self._committed
            self.counters["lost_at_close"] += lost
        if lost:
            log.error(
                "store %s: %d rows could not be written: %s", self.path, lost, self.last_error
            )
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None
        return lost

    # --- the writer thread ----------------------------------------------------------------
    def _write_loop(self, conn: sqlite3.Connection) -> None:
        batch: list[_Row] = []
        stopping = False
        self._prune(conn)  # at open, then every PRUNE_S
        next_prune = time.monotonic() + PRUNE_S
        while True:
            if not stopping:
                if not batch:
                    stopping = self._take(batch, COMMIT_S)
                    if batch and not stopping:
                        self._flush_now.wait(COMMIT_S)  # gather more unless asked to commit now
                if not stopping and len(batch) < BATCH_MAX:
                    stopping = self._take(batch, 0.0)
                self._flush_now.clear()
            if batch:
                if not self._commit(conn, batch):
                    time.sleep(RETRY_S)  # closing too: close() bounds its wait, not the retries
                    continue
                batch = []
            elif stopping:
                break
            if time.monotonic() >= next_prune and self._failing_since is None:
                self._prune(conn)
                next_prune = time.monotonic() + PRUNE_S
        conn.close()

    def _take(self, batch: list[_Row], wait: float) -> bool:
        """Move queued rows into `batch` (up to BATCH_MAX, waiting up to `wait` s for the
        first); True when close()'s stop mark was reached."""
        try:
            item = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
        except queue.Empty:
            return False
        while item is not None:
            batch.append(item)
            if len(batch) >= BATCH_MAX:
                return False
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return False
        return True

    def _commit(self, conn: sqlite3.Connection, batch: list[_Row]) -> bool:
        try:
            # consecutive rows of one statement (poses, groups) go in one executemany: the
            # same rows in the same order, without a statement round per row
            for sql, rows in itertools.groupby(batch, key=operator.itemgetter(0)):
                conn.executemany(sql, [args for _, args in rows])
            conn.commit()
        except sqlite3.Error as exc:
            with contextlib.suppress(sqlite3.Error):
                conn.rollback()
            with self._committed_cv:
                self.counters["write_failures"] += 1
                self.last_error = str(exc)
                if self._failing_since is None:
                    self._failing_since = time.monotonic()
                    log.error("store %s: writes failing (%s); retrying", self.path, exc)
                self._committed_cv.notify_all()
            return False
        with self._committed_cv:
            if self._failing_since is not None:
                log.warning(
                    "store %s: writing again after %.1f s",
                    self.path,
                    time.monotonic() - self._failing_since,
                )
            self._failing_since = None
            self._committed += len(batch)
            self.counters["written"] += len(batch)
            self.counters["commits"] += 1
            self._committed_cv.notify_all()
        return True

    def _prune(self, conn: sqlite3.Connection) -> None:
        """Retention (module docstring); a failure is counted and left for the next round."""
        cutoff = self._wall() - self.retention.max_age_days * 86400.0
        limit = self.retention.max_size_mb * 1e6
        pruned = 0
        try:
            for table in ("poses", "groups"):
                while True:
                    n = conn.execute(
                        f"DELETE FROM {table} WHERE id IN "
                        f"(SELECT id FROM {table} WHERE t_wall < ? LIMIT ?)",
                        (cutoff, PRUNE_ROWS),
                    ).rowcount
                    conn.commit()
                    pruned += n
                    if n < PRUNE_ROWS:
                        break
            while _used_bytes(conn) > limit:
                n = 0
                for table in ("poses", "groups"):
                    n += conn.execute(
                        f"DELETE FROM {table} WHERE id IN "
                        f"(SELECT id FROM {table} ORDER BY id LIMIT ?)",
                        (PRUNE_ROWS,),
                    ).rowcount
                conn.commit()
                pruned += n
                if n == 0:
                    break
        except sqlite3.Error as exc:
            with contextlib.suppress(sqlite3.Error):
                conn.rollback()
            with self._lock:
                self.counters["write_failures"] += 1
                self.last_error = f"retention: {exc}"
        if pruned:
            with self._lock:
                self.counters["pruned_rows"] += pruned
            log.info("store %s: retention deleted %d rows", self.path, pruned)

    # --- state ----------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """The writer's state for the health view: counters, queue depth, the last error."""
        with self._lock:
            failing = self._failing_since
            out: dict[str, Any] = {
                "path": str(self.path),
                "run": self.run,
                "run_started_utc": self.started_utc,
                **self.counters,
                "queued": self._accepted - self._committed,
                "queue_max": self._queue.maxsize,
                "writing": failing is None and self._thread.is_alive(),
                "failing_for_s": None if failing is None else round(time.monotonic() - failing, 3),
                "last_error": self.last_error,
                "max_age_days": self.retention.max_age_days,
                "max_size_mb": self.retention.max_size_mb,
            }
        return out

    # --- reads ----------------------------------------------------------------------------
    def _read(self, sql: str, args: Iterable[Any] = ()) -> list[Any]:
        with self._lock:
            target = self._accepted
        if target > self._committed:
            self._flush_now.set()
            self._wait_committed(target, READ_WAIT_S)
        return self._conn().execute(sql, tuple(args)).fetchall()

    def robots(self) -> list[int]:
        """Robots with a pose in the current run."""
        with self._lock:
            return sorted(self._latest)

    def latest_pose(self, robot: int) -> dict[str, Any] | None:
        """The current run's newest pose of `robot` (largest `t`), None before its first."""
        with self._lock:
            pose = self._latest.get(robot)
            return dict(pose) if pose is not None else None

    def poses(
        self,
        robot: int,
        since: float | None = None,
        until: float | None = None,
        limit: int = 1000,
        *,
        run: int | None = None,
        since_wall: float | None = None,
        until_wall: float | None = None,
    ) -> list[dict[str, Any]]:
        """Poses of `robot`, oldest first, at most `limit`.

        since/until: gateway time (s) of one run, `run` or else the current run, ordered by t.
        since_wall/until_wall: UTC seconds since 1970; alone (no run, no since/until) they
        search every run, ordered by t_wall. No bound at all: the current run."""
        sql = "SELECT body FROM poses WHERE robot = ?"
        args: list[Any] = [robot]
        one_run = run is not None or since is not None or until is not None
        one_run = one_run or (since_wall is None and until_wall is None)
        for cond, value in (
            ("run = ?", (self.run if run is None else run) if one_run else None),
            ("t >= ?", since),
            ("t <= ?", until),
            ("t_wall >= ?", since_wall),
            ("t_wall <= ?", until_wall),
        ):
            if value is not None:
                sql += f" AND {cond}"
                args.append(value)
        sql += " ORDER BY t, id LIMIT ?" if one_run else " ORDER BY t_wall, id LIMIT ?"
        args.append(limit)
        return [json.loads(r[0]) for r in self._read(sql, args)]

    def groups(
        self,
        robot: int | None = None,
        since: float | None = None,
        limit: int = 1000,
        *,
        run: int | None = None,
    ) -> list[dict[str, Any]]:
        """Closed groups of one run (`run`, else the current one) in time order, of one robot
        (signature) or all, from `since` (gateway s)."""
        sql = "SELECT body FROM groups WHERE run = ?"
        args: list[Any] = [self.run if run is None else run]
        if robot is not None:
            sql, args = sql + " AND robot = ?", [*args, robot]
        if since is not None:
            sql, args = sql + " AND t >= ?", [*args, since]
        return [
            json.loads(r[0]) for r in self._read(sql + " ORDER BY t, id LIMIT ?", [*args, limit])
        ]

    def runs(self) -> list[dict[str, Any]]:
        """Every run recorded in the file, oldest first: id, start (UTC, ISO 8601), version."""
        rows = self._read("SELECT id, started_utc, version FROM runs ORDER BY id")
        return [{"run": r[0], "started_utc": r[1], "version": r[2]} for r in rows]

    def document(self, name: str) -> dict[str, Any] | None:
        rows = self._read("SELECT body FROM documents WHERE name = ?", (name,))
        return json.loads(rows[0][0]) if rows else None

    def count(self, table: str, *, run: int | None = None) -> int:
        """Rows of `table` (poses, groups, documents, runs); poses and groups of one `run`."""
        if table not in TABLES:
            raise ValueError(f"no table {table!r}")
        if run is None:
            return int(self._read(f"SELECT COUNT(*) FROM {table}")[0][0])
        if table not in ("poses", "groups"):
            raise ValueError(f"table {table!r} has no runs")
        return int(self._read(f"SELECT COUNT(*) FROM {table} WHERE run = ?", (run,))[0][0])


def _used_bytes(conn: sqlite3.Connection) -> int:
    """Bytes of the file's pages in use (free pages excluded)."""
    pages = int(conn.execute("PRAGMA page_count").fetchone()[0])
    free = int(conn.execute("PRAGMA freelist_count").fetchone()[0])
    size = int(conn.execute("PRAGMA page_size").fetchone()[0])
    return (pages - free) * size
