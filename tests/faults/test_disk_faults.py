"""Disk and database faults under the real gateway process: a full disk (a real tmpfs) under the
database and the captures, another process holding SQLite's write lock, an unusable database
path at start. Fusion and the WebSocket go on, health says why, writing resumes by itself and
nothing accepted is lost.

Recovery times are printed (run with -s), not asserted: the store retries every RETRY_S (1 s).
"""

from __future__ import annotations

import contextlib
import errno
import json
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets.sync.client
from gateway_process import Coordinator, Gateway, tmpfs
from live_gateway import wait_for
from mqtt_broker import Broker, Subscriber


def fill(disk: Path) -> Path:
    """Write a file until the disk is full; returns it (delete it to give the space back)."""
    filler = disk / "filler"
    with filler.open("wb", buffering=0) as f:
        chunk = b"\0" * 65536
        while True:
            try:
                f.write(chunk)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                break
        for small in (4096, 512, 1):  # the last few blocks too
            with contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * small)
    return filler


class PoseListener:
    """A WebSocket client collecting every closed group's pose event in a thread (provisional
    poses, settings provisional_poses, are WebSocket and MQTT only, never stored)."""

    def __init__(self, gw: Gateway) -> None:
        self._connection = websockets.sync.client.connect(gw.base.replace("http", "ws") + "/ws")
        self.ws = self._connection.__enter__()
        self.poses: list[dict[str, Any]] = []
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        with contextlib.suppress(Exception):
            for text in self.ws:
                ev = json.loads(text)
                if ev.get("type") == "pose" and not ev.get("provisional"):
                    self.poses.append(ev)

    def close(self) -> None:
        self._connection.__exit__(None, None, None)
        self._thread.join(timeout=10)


def _stored(db: Path) -> list[tuple[int | None, int]]:
    """(run, index) of every pose in the file."""
    with sqlite3.connect(db) as conn:
        bodies = [json.loads(b) for (b,) in conn.execute("SELECT body FROM poses")]
    return [(b.get("run"), b["index"]) for b in bodies]


def _poses_round(gw: Gateway, coordinator: Coordinator, ws: PoseListener, rounds: int) -> int:
    """`rounds` pairs of key frames, a second apart, ahead of the gateway's clock; waits until
    the WebSocket has each of their poses; returns the last index."""
    start = (coordinator.gateway_ms() // 1000 + 1) * 1000
    want: set[int] = set()
    for i in range(rounds):
        coordinator.send_reports(start + 1000 * i)
        want |= {(start + 1000 * i) // 500, (start + 1000 * i) // 500 + 1}
    wait_for(lambda: want <= {p["index"] for p in ws.poses}, f"poses {sorted(want)}")
    return max(want)


def test_a_full_disk_under_database_and_captures_stops_nothing_and_loses_nothing(
    coordinator: Coordinator, broker: Broker, tmp_path: Path
) -> None:
    with tmpfs(tmp_path / "disk", "6m") as disk:
        gw = Gateway(coordinator, tmp_path)
        gw.db = disk / "gw.sqlite3"
        mqtt = None
        try:
            gw.start("--capture-dir", str(disk / "captures"), "--mqtt", f"127.0.0.1:{broker.port}")
            mqtt = Subscriber(broker, "wmsn/robots/+/pose")
            ws = PoseListener(gw)
            coordinator.send_reports(0)
            _poses_round(gw, coordinator, ws, 1)
            filler = fill(disk)

            last = _poses_round(gw, coordinator, ws, 4)  # fusion and the WebSocket go on

            def on_mqtt() -> set[int]:
                return {json.loads(m.payload)["index"] for m in mqtt.received()}

            wait_for(lambda: set(range(last - 7, last + 1)) <= on_mqtt(), "the poses on MQTT")
            health = wait_for(
                lambda: (
                    (h := gw.get("/health"))
                    and h["store"]["write_failures"] > 0
                    and h["capture"]["paused"]
                    and h
                ),
                "health to say the store and the capture cannot write",
            )
            assert "full" in health["store"]["last_error"]
            assert health["store"]["writing"] is False and health["store"]["queued"] > 0
            assert health["capture"]["paused"] == "capture paused: disk full"
            current = gw.get("/robots/1")
            assert current is not None and current["index"] == last  # still current

            filler.unlink()
            freed = time.monotonic()
            wait_for(
                lambda: (
                    (h := gw.get("/health"))
                    and h["store"]["queued"] == 0
                    and h["store"]["writing"]
                    and h["capture"]["paused"] is None
                ),
                "the store and the capture to write again",
            )
            print(
                f"\nfull disk: writing again {time.monotonic() - freed:.2f} s after space returned"
            )
            health = gw.get("/health")
            assert health["capture"]["dropped"] > 0 and health["store"]["dropped_queue_full"] == 0
            _poses_round(gw, coordinator, ws, 1)
            ws.close()
            assert gw.stop() == 0, gw.log_text()
        finally:
            gw.stop()
            if mqtt is not None:
                mqtt.close()
        # Every pose the WebSocket saw is in the database, once.
        seen = sorted((p.get("run"), p["index"]) for p in ws.poses)
        assert sorted(_stored(gw.db)) == seen
        # The capture reads back whole: cut back to whole records when the disk filled.
        from gateway.io.capture import read_capture

        (capture,) = (disk / "captures").glob("*.wcap")
        assert read_capture(capture).damage is None


def test_sigterm_on_a_full_disk_is_a_clean_exit_that_says_what_was_not_written(
    coordinator: Coordinator, tmp_path: Path
) -> None:
    with tmpfs(tmp_path / "disk", "4m") as disk:
        gw = Gateway(coordinator, tmp_path)
        gw.db = disk / "gw.sqlite3"
        try:
            gw.start()
            ws = PoseListener(gw)
            coordinator.send_reports(0)
            _poses_round(gw, coordinator, ws, 1)
            fill(disk)
            _poses_round(gw, coordinator, ws, 2)
            wait_for(lambda: gw.get("/health")["store"]["write_failures"] > 0, "a failed write")
            ws.close()
        finally:
            code = gw.stop()
    log = gw.log_text()
    assert code == 0 and "Traceback" not in log, log
    assert "rows could not be written: database or disk is full" in log


def test_a_full_capture_disk_at_start_pauses_the_capture_not_the_gateway(
    coordinator: Coordinator, tmp_path: Path
) -> None:
    with tmpfs(tmp_path / "captures", "1m") as disk:
        filler = fill(disk)
        gw = Gateway(coordinator, tmp_path)
        try:
            gw.start("--capture-dir", str(disk))
            ws = PoseListener(gw)
            coordinator.send_reports(0)
            _poses_round(gw, coordinator, ws, 1)
            assert gw.get("/health")["capture"]["paused"] == "capture paused: disk full"
            filler.unlink()
            wait_for(lambda: gw.get("/health")["capture"]["paused"] is None, "capture to resume")
            ws.close()
        finally:
            assert gw.stop() == 0, gw.log_text()


LOCK_HOLD_S = 40.0
LOCKER = """
import sqlite3, sys
conn = sqlite3.connect(sys.argv[1], isolation_level=None)
conn.execute("BEGIN IMMEDIATE")  # SQLite's write lock, as a backup or a pruning job takes it
print("locked", flush=True)
sys.stdin.readline()
conn.execute("ROLLBACK")
"""


def test_another_process_holding_the_write_lock_stalls_nothing_and_loses_nothing(
    coordinator: Coordinator, tmp_path: Path
) -> None:
    gw = Gateway(coordinator, tmp_path)
    try:
        gw.start()
        ws = PoseListener(gw)
        coordinator.send_reports(0)
        _poses_round(gw, coordinator, ws, 1)
        wait_for(lambda: len(_stored(gw.db)) >= 2, "the first poses on disk")

        locker = subprocess.Popen(
            [sys.executable, "-c", LOCKER, str(gw.db)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert locker.stdout is not None and locker.stdin is not None
        assert locker.stdout.readline().strip() == "locked"
        held = time.monotonic()
        slowest, answers = 0.0, 0
        try:
            # Poses flow and health is asked all along, for LOCK_HOLD_S (the backup or pruning
            # job that motivated this holds the lock for tens of seconds).
            while time.monotonic() - held < LOCK_HOLD_S:
                last = _poses_round(gw, coordinator, ws, 1)
                for _ in range(5):
                    t = time.monotonic()
                    health = httpx.get(gw.base + "/health", timeout=5.0).json()
                    slowest, answers = max(slowest, time.monotonic() - t), answers + 1
                    time.sleep(0.1)
            assert health["store"]["write_failures"] > 0, "the store never met the lock"
            assert "locked" in health["store"]["last_error"] and health["store"]["queued"] > 0
            # A reader still gets answers: the current pose and the history on disk.
            assert gw.get("/robots/1")["index"] == last
            history = gw.get("/robots/1/poses")
            assert history and {p["run"] for p in history} == {ws.poses[0]["run"]}
        finally:
            locker.stdin.write("\n")
            locker.stdin.flush()
            locker.wait(timeout=10)
        released = time.monotonic()
        print(
            f"\nwrite lock held {released - held:.1f} s; slowest of {answers} /health answers "
            f"{slowest * 1000:.0f} ms; {len(ws.poses)} poses on the WebSocket"
        )
        wait_for(lambda: gw.get("/health")["store"]["queued"] == 0, "the queued rows written")
        print(f"written {time.monotonic() - released:.2f} s after the lock was released")
        ws.close()
    finally:
        assert gw.stop() == 0, gw.log_text()
    assert sorted(_stored(gw.db)) == sorted((p.get("run"), p["index"]) for p in ws.poses)


@pytest.mark.parametrize("case", ["missing folder", "read-only folder"])
def test_an_unusable_database_path_is_one_sentence_and_exit_2(tmp_path: Path, case: str) -> None:
    if case == "missing folder":
        db = tmp_path / "no" / "such" / "gw.sqlite3"
        expected = f"the folder {db.parent} does not exist"
        ctx: contextlib.AbstractContextManager[Any] = contextlib.nullcontext()
    else:
        ctx = tmpfs(tmp_path / "ro", "1m")
        db = tmp_path / "ro" / "gw.sqlite3"
        expected = f"{db.parent} is read-only"
    with ctx:
        if case == "read-only folder":
            subprocess.run(["mount", "-o", "remount,ro", str(db.parent)], check=True)
        cmd = [sys.executable, "-m", "gateway", "run", "--serial", "/dev/null", "--db", str(db)]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert expected in done.stderr and str(db) in done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
