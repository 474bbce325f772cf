"""Pose history in bounded pages, against the real gateway process and its real SQLite file.

Two runs of `python -m gateway run` on a pty coordinator (tests/faults/gateway_process.py)
produce poses; a third run, which receives nothing, serves them, so the history cannot move
while it is read. It is walked page by page through the `Link: rel="next"` headers and compared
with the rows of the database file itself (the oracle: every pose once, in (t_wall, id)
order). Bounds: the page size is capped, wall-clock bounds reach across runs, and
every bad parameter is a 422 naming it. On the code before pages (oldest first, no `Link`,
limit up to 100000, no wall bounds in the API) every test here fails.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from gateway_process import Coordinator, Gateway
from live_gateway import wait_for

ROUNDS = (4, 5)  # report pairs per run, two poses each (at most ~5 s ahead of the gateway)


def _file_poses(db: Path) -> list[dict[str, Any]]:
    """Every pose row of the file, newest first by (t_wall, id)."""
    with sqlite3.connect(db) as conn:
        rows = conn.execute("SELECT body FROM poses ORDER BY t_wall DESC, id DESC").fetchall()
    return [json.loads(r[0]) for r in rows]


def _key(p: dict[str, Any]) -> tuple[int, int, int]:
    return p["run"], p["index"], p.get("revision") or 0


def _walk(url: str, **params: Any) -> tuple[list[dict[str, Any]], list[int]]:
    """Follow rel="next" from the first page: all poses in order, and each page's size."""
    poses: list[dict[str, Any]] = []
    sizes: list[int] = []
    r = httpx.get(url, params=params, timeout=10.0)
    while True:
        assert r.status_code == 200, r.text
        page = r.json()
        assert isinstance(page, list)
        poses += page
        sizes.append(len(page))
        nxt = r.links.get("next", {}).get("url")
        if nxt is None:
            return poses, sizes
        assert len(sizes) < 1000, "the pages never end"
        r = httpx.get(nxt, timeout=10.0)


def _run(gw: Gateway, coordinator: Coordinator, rounds: int) -> None:
    """A gateway run: `rounds` pairs of key frames a second apart, until their poses are in
    the file (the last group may close only at the stop); then SIGTERM, which closes and
    commits everything."""
    gw.start()
    before = len(_file_poses(gw.db))
    coordinator.send_reports(0)  # makes the nodes known: the gateway beacons them
    start = (coordinator.gateway_ms() // 1000 + 1) * 1000
    for i in range(rounds):
        coordinator.send_reports(start + 1000 * i)
    wait_for(lambda: len(_file_poses(gw.db)) >= before + 2 * rounds, "the run's poses on disk")
    assert gw.stop() == 0
    coordinator.frames()  # what the stopped process wrote


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Gateway, list[Any]]]:
    """A gateway that ran twice, running a third time with no data; yields it and the file's
    poses, newest first."""
    coordinator = Coordinator()
    gw = Gateway(coordinator, tmp_path_factory.mktemp("api_pages"))
    try:
        for rounds in ROUNDS:
            _run(gw, coordinator, rounds)
        stored = _file_poses(gw.db)
        assert len({p["run"] for p in stored}) == 2
        gw.start()
        yield gw, stored
    finally:
        gw.stop()
        coordinator.close()


def test_default_is_the_current_run_newest_first(two_runs: tuple[Gateway, list[Any]]) -> None:
    gw, stored = two_runs
    r = httpx.get(gw.base + "/robots/1/poses", timeout=10.0)
    assert r.status_code == 200 and r.json() == [] and "next" not in r.links  # nothing this run
    # the newest page of every run: the 100 (the default limit) newest, newest first
    r = httpx.get(gw.base + "/robots/1/poses", params={"since_wall": 0}, timeout=10.0)
    assert [_key(p) for p in r.json()] == [_key(p) for p in stored[:100]]


def test_pages_walk_every_pose_exactly_once_newest_first(
    two_runs: tuple[Gateway, list[Any]],
) -> None:
    gw, stored = two_runs
    url = gw.base + "/robots/1/poses"
    everything = {"since_wall": 0.0}  # wall bounds alone: every run
    for limit in (1, 3, 7, 1000):
        poses, sizes = _walk(url, limit=limit, **everything)
        assert [_key(p) for p in poses] == [_key(p) for p in stored], limit
        assert max(sizes) <= limit and (len(sizes) == 1 or min(sizes[:-1]) == limit)
    oldest_first, _ = _walk(url, limit=4, order="asc", **everything)
    assert [_key(p) for p in oldest_first] == [_key(p) for p in reversed(stored)]


def test_wall_clock_bounds_are_kept_across_runs(two_runs: tuple[Gateway, list[Any]]) -> None:
    gw, stored = two_runs
    walls = sorted(p["t_wall"] for p in stored)
    lo, hi = walls[3], walls[-4]  # both runs inside, three poses cut off at each end
    runs = {p["run"] for p in stored if lo <= p["t_wall"] <= hi}
    assert len(runs) == 2, "the window should span both runs"
    poses, _ = _walk(gw.base + "/robots/1/poses", limit=2, since_wall=lo, until_wall=hi)
    assert [_key(p) for p in poses] == [_key(p) for p in stored if lo <= p["t_wall"] <= hi]
    assert all(lo <= p["t_wall"] <= hi for p in poses)


@pytest.mark.parametrize(
    ("query", "param"),
    [
        ("limit=1001", "limit"),
        ("limit=100000", "limit"),
        ("limit=0", "limit"),
        ("order=newest", "order"),
        ("since_wall=nan", "since_wall"),
        ("until_wall=-5", "until_wall"),
        ("since_wall=1800000100&until_wall=1800000000", "until_wall"),
        ("since=5&until=1", "until"),
        ("before=yesterday", "before"),
        ("after=1.5_0", "after"),
        ("before=" + "9" * 80 + "_1", "before"),
    ],
)
def test_bad_page_parameters_are_422_naming_them(
    two_runs: tuple[Gateway, list[Any]], query: str, param: str
) -> None:
    gw, _ = two_runs
    r = httpx.get(f"{gw.base}/robots/1/poses?{query}", timeout=10.0)
    assert r.status_code == 422, r.text
    assert [e["loc"][-1] for e in r.json()["detail"]] == [param]
