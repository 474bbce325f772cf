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
`put_document` put the row on a bounded queue (`queue_max`, a deque under the store's lock:
adding a row wakes nobody); one writer thread commits them in batches, at once when `flush()`
asks, else every COMMIT_S. `add_pose` and `add_group` return the record's JSON as stored
(`encode_event` of the stamped record): the bytes the WebSocket and MQTT send for it, so the
caller can publish them without encoding the record again. A failed commit (disk full,
SQLITE_BUSY while another process holds the write lock, an I/O error) is rolled back, counted
and retried every RETRY_S with the same rows, so nothing accepted is lost and writing resumes
by itself within RETRY_S of the cause going away. While the queue is full (a long outage) new
rows are refused and counted (`dropped_queue_full`); accepted ones are kept. `stats()` says all
of it for the health view. A `kill -9` loses what was not yet committed: at most COMMIT_S of
rows while the disk is healthy.

Reads never wait for the writer. The file is in WAL mode and reads use query-only connections,
so a commit (or another process's write lock) never holds a reader up. The read connections
are a pool of at most READ_CONNECTIONS shared by every thread that reads (each connection keeps
its SQLite page cache, about 2 MB, for as long as it lives): a web server's thread pool grows
threads under load and keeps them, and one connection per thread kept all of their caches
after the load was gone. A read takes an idle connection, or opens one while fewer are open,
or waits for one.
Rows accepted and not yet committed are kept in memory beside the queue, with the id the
store gave them at `add_*` (ids are assigned here, not by SQLite: run * 2^32 + a count, so ids
of different runs never collide and grow with time), and every read merges them
with what is on disk (one id is one row: a row committed while the read runs counts once).
So a read sees every pose and group accepted before it started, at once, through a disk
outage too; the bound on "promptly" is zero, not COMMIT_S. `latest_pose` and `robots` answer
from memory (the newest pose of every robot of the current run, kept by `add_pose`): their cost
does not depend on the history's length. The price of the in-memory rows: a read filters the
pending rows of its robot one by one, cheap while the writer keeps up (COMMIT_S of rows),
linear in the backlog during a long outage.

History order and cursors. `pose_page` answers newest first (or oldest first) by the key
(t_wall, id): UTC wall time, then the store's id among equal times (revisions of one pose). A
`Cursor` is that key of one pose; `before`/`after` take the poses strictly before/after it,
and a page says the cursor of its last pose when more follow, so walking the pages returns
every pose once. Within one run t_wall = start + t, so this is also t's order (to the
microsecond t_wall is rounded to). Rows of a file written before runs were recorded have no
t_wall: they are reached with `run=0` and have no cursor.

Retention: every PRUNE_S the writer deletes poses and groups older than `max_age_days`, then
the oldest ones until the rows use at most `max_size_mb` (gateway.config.RetentionSettings;
defaults 30 days and 1024 MB). Freed pages are reused by SQLite; the file is never shrunk
(`VACUUM` it offline to give the space back). Documents and the runs table are kept.

A database whose folder is missing, read-only or not SQLite raises `StoreError` at open: one
sentence naming the path (the CLI exits 2 with it).

Not covered: several gateways writing one file (each would start its own runs; rows stay apart
but "latest" and the rows not yet committed are per process).
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import json
import logging
import math
import os
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from gateway import __version__
from gateway.config import RetentionSettings
from gateway.io.json_records import encode_event

log = logging.getLogger("wmsn.store")

COMMIT_S = 0.5  # the writer commits at least this often while rows wait
RETRY_S = 1.0  # wait after a failed commit before trying the same rows again
READ_WAIT_S = 1.0  # longest a read waits for the writer to commit earlier rows
PRUNE_S = 60.0  # retention runs this often
BUSY_TIMEOUT_S = 0.5  # the writer's SQLite busy timeout: then it counts a failure and retries
BATCH_MAX = 5000  # rows per transaction
QUEUE_MAX = 200_000  # rows accepted and not yet committed (about 100 MB of pose JSON)
PRUNE_ROWS = 500  # rows deleted per statement while pruning
READ_CONNECTIONS = 4  # read connections open at most, shared by every reading thread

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
CREATE INDEX IF NOT EXISTS poses_run_robot_wall ON poses (run, robot, t_wall);
CREATE INDEX IF NOT EXISTS poses_robot_wall ON poses (robot, t_wall);
CREATE INDEX IF NOT EXISTS poses_wall ON poses (t_wall);
CREATE INDEX IF NOT EXISTS groups_run_wall ON groups (run, t_wall);
CREATE INDEX IF NOT EXISTS groups_wall ON groups (t_wall);
DROP INDEX IF EXISTS poses_robot_t;
DROP INDEX IF EXISTS poses_run_robot_t;
DROP TABLE IF EXISTS nodes;
"""
TABLES = ("poses", "groups", "documents", "runs")
_INSERT = {
    "poses": "INSERT INTO poses (id, run, robot, t, t_wall, body) VALUES (?, ?, ?, ?, ?, ?)",
    "groups": "INSERT INTO groups (id, run, robot, t, t_wall, body) VALUES (?, ?, ?, ?, ?, ?)",
    "documents": "INSERT INTO documents (name, updated, body) VALUES (?, ?, ?) "
    "ON CONFLICT (name) DO UPDATE SET updated = excluded.updated, body = excluded.body",
}
RUN_ID_SHIFT = 32  # a row's id is run * 2^32 + its count in the run

# A pose or group row: id, run, robot, t, t_wall, body (JSON text).
_Record = tuple[int, int, int, float, float, str]
_Row = tuple[str, tuple[Any, ...]]  # table, its row (a _Record, or name, updated, body)
Order = Literal["desc", "asc"]


@dataclass(frozen=True, order=True)
class Cursor:
    """The history key of one row: UTC wall time (s), then the store's id. Written as
    "T_ID" (`str`), e.g. "1800000009.5_7730941132801"; `parse` reads that back."""

    t_wall: float
    id: int

    def __str__(self) -> str:
        return f"{self.t_wall!r}_{self.id}"

    @classmethod
    def parse(cls, text: str) -> Cursor:
        """ValueError (one sentence) for anything `str` does not write."""
        wall, sep, ident = text.partition("_")
        try:
            cursor = cls(float(wall), int(ident))
        except ValueError:
            cursor = None
        if not sep or cursor is None or not math.isfinite(cursor.t_wall) or cursor.id < 1:
            raise ValueError(f"{text!r} is not a cursor: a page's T_ID (wall time, id)")
        return cursor


@dataclass(frozen=True)
class Page:
    """One page of history: `bodies`, each one record's JSON text, in the asked order;
    `next`, the cursor of the last one when more rows match, else None."""

    bodies: list[str]
    next: Cursor | None

    def records(self) -> list[dict[str, Any]]:
        return [json.loads(b) for b in self.bodies]


@dataclass(frozen=True)
class _Query:
    """What one history read asks for (`Store.pose_page`, `Store.groups`)."""

    table: str
    robot: int | None
    run: int | None
    since: float | None
    until: float | None
    since_wall: float | None
    until_wall: float | None
    before: Cursor | None
    after: Cursor | None
    order: Order
    limit: int

    def where(self) -> tuple[str, list[Any]]:
        conds: list[str] = []
        args: list[Any] = []
        for cond, value in (
            ("robot = ?", self.robot),
            ("run = ?", self.run),
            ("t >= ?", self.since),
            ("t <= ?", self.until),
            ("t_wall >= ?", self.since_wall),
            ("t_wall <= ?", self.until_wall),
        ):
            if value is not None:
                conds.append(cond)
                args.append(value)
        for cond, cursor in (
            ("(t_wall, id) < (?, ?)", self.before),
            ("(t_wall, id) > (?, ?)", self.after),
        ):
            if cursor is not None:
                conds.append(cond)
                args += [cursor.t_wall, cursor.id]
        return " AND ".join(conds) or "1", args

    def matches(self, rec: _Record) -> bool:
        """The same test as `where`, on a row not yet committed."""
        ident, run, robot, t, wall, _ = rec
        key = Cursor(wall, ident)
        return not (
            (self.robot is not None and robot != self.robot)
            or (self.run is not None and run != self.run)
            or (self.since is not None and t < self.since)
            or (self.until is not None and t > self.until)
            or (self.since_wall is not None and wall < self.since_wall)
            or (self.until_wall is not None and wall > self.until_wall)
            or (self.before is not None and not key < self.before)
            or (self.after is not None and not key > self.after)
        )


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
        # the read connections: idle ones, and how many are open (idle or in a read)
        self._readers: list[sqlite3.Connection] = []
        self._readers_open = 0
        self._readers_cv = threading.Condition(threading.Lock())
        self._lock = threading.Lock()
        self._committed_cv = threading.Condition(self._lock)
        # accepted rows the writer has not taken yet (at most queue_max), oldest first; the
        # writer waits on _wake for a flush, close or a full batch, else COMMIT_S
        self._queue: deque[_Row] = deque()
        self._queue_max = queue_max
        self._wake = threading.Condition(self._lock)
        self._flush_now = False
        self._stopping = False
        self._latest: dict[int, dict[str, Any]] = {}
        # accepted, not yet committed: per table, per robot, in id order; documents by name
        self._pending: dict[str, dict[int, deque[_Record]]] = {"poses": {}, "groups": {}}
        self._pending_documents: dict[str, tuple[str, float, str]] = {}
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
        self._next_id = (self.run << RUN_ID_SHIFT) + 1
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

    def _open_reader(self) -> sqlite3.Connection:
        """A new query-only read connection (WAL: it never waits for the writer's commits),
        usable from any thread, one at a time (the pool hands it to one read at a time)."""
        conn = sqlite3.connect(self.path, timeout=5.0, check_same_thread=False)
        conn.execute("PRAGMA query_only = ON")
        return conn

    def _take_reader(self) -> sqlite3.Connection:
        """An idle read connection, a new one while fewer than READ_CONNECTIONS are open, or
        the first one given back."""
        with self._readers_cv:
            while not self._readers and self._readers_open >= READ_CONNECTIONS:
                self._readers_cv.wait()
            if self._readers:
                return self._readers.pop()
            self._readers_open += 1
        try:
            return self._open_reader()
        except BaseException:
            with self._readers_cv:
                self._readers_open -= 1
                self._readers_cv.notify()
            raise

    def _give_back(self, conn: sqlite3.Connection) -> None:
        """A read's connection back to the pool; closed instead once the store is."""
        with self._readers_cv:
            if not self._closed:
                self._readers.append(conn)
                self._readers_cv.notify()
                return
            self._readers_open -= 1
            self._readers_cv.notify()
        conn.close()

    # --- writes ---------------------------------------------------------------------------
    def add_pose(self, pose: dict[str, Any]) -> bytes | None:
        """Stamp `pose` with run and t_wall and queue it: its JSON as stored (module
        docstring), None when the queue is full."""
        return self._add_record("poses", pose)

    def add_group(self, group: dict[str, Any]) -> bytes | None:
        """Stamp `group` with run and t_wall and queue it: its JSON as stored (module
        docstring), None when the queue is full."""
        return self._add_record("groups", group)

    def put_document(self, name: str, body: dict[str, Any], updated: float) -> bool:
        """A named JSON document (the node map, the camera set), replaced as a whole."""
        row = (name, updated, json.dumps(body, sort_keys=True))
        with self._lock:
            if not self._put(("documents", row)):
                return False
            self._pending_documents[name] = row
        return True

    def _add_record(self, table: str, record: dict[str, Any]) -> bytes | None:
        """Stamp `record` in place (run, t_wall), queue it under the next id and keep it with
        the pending rows; for a pose, the robot's latest too. The stored JSON has no NaN or
        Infinity (null instead: the WebSocket's and REST's encoding), so reads pass it on."""
        robot, t = int(record["robot"]), float(record["t"])
        run = self.run
        record["run"] = run
        record["t_wall"] = wall = round(self.started_wall + t, 6)
        data = encode_event(record)
        body = data.decode("utf-8")
        with self._lock:
            rec: _Record = (self._next_id, run, robot, t, wall, body)
            if not self._put((table, rec)):
                return None
            self._next_id += 1
            per_robot = self._pending[table]
            rows = per_robot.get(robot)
            if rows is None:
                per_robot[robot] = rows = deque()
            rows.append(rec)
            if table == "poses":
                old = self._latest.get(robot)
                if old is None or t >= float(old["t"]):
                    self._latest[robot] = record
        return data

    def _put(self, row: _Row) -> bool:
        """Queue `row` (the caller holds the lock); False, counted, when the queue is full."""
        if self._closed:
            raise ValueError(f"store {self.path} is closed")
        waiting = len(self._queue)
        if waiting >= self._queue_max:
            self.counters["dropped_queue_full"] += 1
            if self.counters["dropped_queue_full"] == 1:
                log.error("store %s: write queue full, new rows are dropped", self.path)
            return False
        self._queue.append(row)
        if waiting + 1 == BATCH_MAX:
            self._wake.notify()  # a full batch: no reason to wait for COMMIT_S
        self._accepted += 1
        self.counters["accepted"] += 1
        return True

    def flush(self, wait: float = 0.0) -> bool:
        """Ask the writer to commit everything accepted so far. Returns at once unless `wait`
        (seconds) is given; True when all of it is committed."""
        with self._lock:
            target = self._accepted
            if self._committed < target:
                self._flush_now = True
                self._wake.notify()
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
        with self._lock:
            self._stopping = True  # the writer commits what is queued, then stops
            self._wake.notify()
        self._thread.join(timeout)
        with self._lock:
            lost = self._accepted - self._committed
            self.counters["lost_at_close"] += lost
        if lost:
            log.error(
                "store %s: %d rows could not be written: %s", self.path, lost, self.last_error
            )
        with self._readers_cv:  # the idle read connections (a read still running closes its own)
            idle, self._readers = self._readers, []
            self._readers_open -= len(idle)
        for conn in idle:
            conn.close()
        return lost

    # --- the writer thread ----------------------------------------------------------------
    def _write_loop(self, conn: sqlite3.Connection) -> None:
        batch: list[_Row] = []
        self._prune(conn)  # at open, then every PRUNE_S
        next_prune = time.monotonic() + PRUNE_S
        while True:
            stopping = self._take(batch)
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

    def _take(self, batch: list[_Row]) -> bool:
        """Move queued rows into `batch` (up to BATCH_MAX). With an empty batch, first wait up
        to COMMIT_S for a flush, close() or a full batch (rows that came meanwhile go too).
        True when close() asked to stop and nothing is left queued."""
        with self._lock:
            if not batch and not (
                self._flush_now or self._stopping or len(self._queue) >= BATCH_MAX
            ):
                self._wake.wait(COMMIT_S)
            self._flush_now = False
            rows, room = self._queue, BATCH_MAX - len(batch)
            if len(rows) <= room:
                batch += rows
                rows.clear()
            else:
                batch += (rows.popleft() for _ in range(room))
            return self._stopping and not rows

    def _commit(self, conn: sqlite3.Connection, batch: list[_Row]) -> bool:
        # one executemany per table (rows keep their order within it; ids are already given)
        by_table: dict[str, list[tuple[Any, ...]]] = {}
        for table, row in batch:
            by_table.setdefault(table, []).append(row)
        try:
            for table, rows in by_table.items():
                conn.executemany(_INSERT[table], rows)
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
            self._release_pending(by_table)
            self._committed += len(batch)
            self.counters["written"] += len(batch)
            self.counters["commits"] += 1
            self._committed_cv.notify_all()
        return True

    def _release_pending(self, committed: dict[str, list[tuple[Any, ...]]]) -> None:
        """Forget the in-memory copies of rows now on disk (the caller holds the lock)."""
        for table in ("poses", "groups"):
            if table not in committed:
                continue
            last = committed[table][-1][0]  # ids grow in queue order
            per_robot = self._pending[table]
            for robot in {row[2] for row in committed[table]}:
                rows = per_robot[robot]
                while rows and rows[0][0] <= last:
                    rows.popleft()
                if not rows:
                    del per_robot[robot]
        for name, updated, body in committed.get("documents", ()):
            if self._pending_documents.get(name) == (name, updated, body):
                del self._pending_documents[name]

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
                "queue_max": self._queue_max,
                "writing": failing is None and self._thread.is_alive(),
                "failing_for_s": None if failing is None else round(time.monotonic() - failing, 3),
                "last_error": self.last_error,
                "max_age_days": self.retention.max_age_days,
                "max_size_mb": self.retention.max_size_mb,
            }
        return out

    # --- reads ----------------------------------------------------------------------------
    def _read(self, sql: str, args: Iterable[Any] = ()) -> list[Any]:
        conn = self._take_reader()
        try:
            return conn.execute(sql, tuple(args)).fetchall()
        finally:
            self._give_back(conn)

    def robots(self) -> list[int]:
        """Robots with a pose in the current run (from memory: no scan of the history)."""
        with self._lock:
            return sorted(self._latest)

    def latest_pose(self, robot: int) -> dict[str, Any] | None:
        """The current run's newest pose of `robot` (largest `t`), None before its first."""
        with self._lock:
            pose = self._latest.get(robot)
            return dict(pose) if pose is not None else None

    def pose_page(
        self,
        robot: int,
        since: float | None = None,
        until: float | None = None,
        limit: int = 100,
        *,
        run: int | None = None,
        since_wall: float | None = None,
        until_wall: float | None = None,
        before: Cursor | None = None,
        after: Cursor | None = None,
        order: Order = "desc",
    ) -> Page:
        """Poses of `robot`, at most `limit`, newest first (`order="asc"`: oldest first) by
        (t_wall, id); `before`/`after` keep those strictly before/after a cursor.

        since/until: gateway time (s) of one run, `run` or else the current run.
        since_wall/until_wall: UTC seconds since 1970; alone (no run, no since/until) they
        search every run. No bound at all: the current run."""
        one_run = run is not None or since is not None or until is not None
        one_run = one_run or (since_wall is None and until_wall is None)
        if one_run:
            run = self.run if run is None else run
            since_wall, until_wall = self._walls_of(run, since, until, since_wall, until_wall)
        q = _Query(
            "poses", robot, run, since, until, since_wall, until_wall, before, after, order, limit
        )
        return self._page(q)

    def poses(self, robot: int, *args: Any, **kwargs: Any) -> list[dict[str, Any]]:
        """`pose_page`'s poses as records."""
        return self.pose_page(robot, *args, **kwargs).records()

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
        run = self.run if run is None else run
        since_wall, _ = self._walls_of(run, since, None, None, None)
        q = _Query("groups", robot, run, since, None, since_wall, None, None, None, "asc", limit)
        return self._page(q).records()

    def _walls_of(
        self,
        run: int,
        since: float | None,
        until: float | None,
        since_wall: float | None,
        until_wall: float | None,
    ) -> tuple[float | None, float | None]:
        """Wall-clock bounds implied by gateway-time bounds in `run` (t_wall = start + t,
        rounded the same way, so none excludes a row the t bound keeps), so the (run, robot,
        t_wall) index serves both; the tighter of those and the ones given."""
        start = self.started_wall if run == self.run else self._run_start(run)
        if start is None:
            return since_wall, until_wall
        if since is not None:
            implied = round(start + since, 6)
            since_wall = implied if since_wall is None else max(since_wall, implied)
        if until is not None:
            implied = round(start + until, 6)
            until_wall = implied if until_wall is None else min(until_wall, implied)
        return since_wall, until_wall

    def _run_start(self, run: int) -> float | None:
        rows = self._read("SELECT started_wall FROM runs WHERE id = ?", (run,))
        return float(rows[0][0]) if rows else None

    def _page(self, q: _Query) -> Page:
        """Rows on disk and rows still pending that match `q`, merged by (t_wall, id)."""
        with self._lock:  # before the disk read: a row committed meanwhile is then in both
            pending = [r for r in self._pending_rows(q.table, q.robot) if q.matches(r)]
        where, args = q.where()
        desc = q.order == "desc"
        way = "DESC" if desc else "ASC"
        rows = self._read(
            f"SELECT t_wall, id, body FROM {q.table} WHERE {where} "
            f"ORDER BY t_wall {way}, id {way} LIMIT ?",
            [*args, q.limit + 1],
        )
        merged = {ident: (wall, ident, body) for wall, ident, body in rows}
        merged.update({r[0]: (r[4], r[0], r[5]) for r in pending})
        ordered = sorted(
            merged.values(),
            key=lambda r: (-math.inf if r[0] is None else r[0], r[1]),
            reverse=desc,
        )
        page = ordered[: q.limit]
        last = page[-1] if page else None
        more = len(ordered) > q.limit and last is not None and last[0] is not None
        return Page(
            [_json_text(body) for _, _, body in page],
            Cursor(last[0], last[1]) if more and last is not None else None,
        )

    def _pending_rows(self, table: str, robot: int | None) -> Iterable[_Record]:
        """Rows of `table` not yet committed, of one robot or all (the caller holds the lock)."""
        per_robot = self._pending[table]
        if robot is not None:
            return per_robot.get(robot, ())
        return (r for rows in per_robot.values() for r in rows)

    def runs(self) -> list[dict[str, Any]]:
        """Every run recorded in the file, oldest first: id, start (UTC, ISO 8601), version."""
        rows = self._read("SELECT id, started_utc, version FROM runs ORDER BY id")
        return [{"run": r[0], "started_utc": r[1], "version": r[2]} for r in rows]

    def document(self, name: str) -> dict[str, Any] | None:
        """The document last put under `name` (committed or not), None if never."""
        with self._lock:
            pending = self._pending_documents.get(name)
        if pending is not None:
            return dict(json.loads(pending[2]))
        rows = self._read("SELECT body FROM documents WHERE name = ?", (name,))
        return json.loads(rows[0][0]) if rows else None

    def count(self, table: str, *, run: int | None = None) -> int:
        """Rows of `table` (poses, groups, documents, runs) committed, after asking the writer to
        commit what was accepted (waits up to READ_WAIT_S); poses and groups of one `run`."""
        if table not in TABLES:
            raise ValueError(f"no table {table!r}")
        self.flush(wait=READ_WAIT_S)
        if run is None:
            return int(self._read(f"SELECT COUNT(*) FROM {table}")[0][0])
        if table not in ("poses", "groups"):
            raise ValueError(f"table {table!r} has no runs")
        return int(self._read(f"SELECT COUNT(*) FROM {table} WHERE run = ?", (run,))[0][0])


def _json_text(body: str) -> str:
    """A stored body as JSON: rows written before bodies were stored without NaN get it
    replaced by null now (the check is a substring test, the rewrite rare)."""
    if "NaN" in body or "Infinity" in body:
        return encode_event(json.loads(body)).decode("utf-8")
    return body


def _used_bytes(conn: sqlite3.Connection) -> int:
    """Bytes of the file's pages in use (free pages excluded)."""
    pages = int(conn.execute("PRAGMA page_count").fetchone()[0])
    free = int(conn.execute("PRAGMA freelist_count").fetchone()[0])
    size = int(conn.execute("PRAGMA page_size").fetchone()[0])
    return (pages - free) * size
