"""CSV exports round-trip to the same values as the JSON: `replay --format csv` against
`replay` (JSON lines) on one capture, and the API's `?format=csv` / `Accept: text/csv`
against its JSON answers, over a real SQLite store filled with those records."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from report_rooms import Room

from gateway.api.app import create_app
from gateway.api.models import (
    CamerasDocument,
    Health,
    Measurements,
    Node,
    NodeMap,
    NodeMapStatus,
    PosePrediction,
)
from gateway.cli import main
from gateway.io.store import Store
from gateway.report.exports import from_csv, to_csv


def replay(room: Room, tmp_path: Path, fmt: str) -> tuple[str, str]:
    poses, groups = tmp_path / f"poses.{fmt}", tmp_path / f"groups.{fmt}"
    args = ["replay", str(room.capture), "--cameras", str(room.cameras), "--format", fmt]
    assert main([*args, "--out", str(poses), "--groups", str(groups)]) == 0
    return poses.read_text(), groups.read_text()


@pytest.fixture(scope="module")
def records(room1: Room, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("csv")
    poses, groups = replay(room1, d, "jsonl")
    poses_csv, groups_csv = replay(room1, d, "csv")
    return {
        "poses": [json.loads(x) for x in poses.splitlines()],
        "groups": [json.loads(x) for x in groups.splitlines()],
        "poses_csv": poses_csv,
        "groups_csv": groups_csv,
    }


def test_replay_csv_reads_back_as_the_json_lines(records: dict[str, Any]) -> None:
    assert len(records["poses"]) > 150 and len(records["groups"]) > 150
    assert from_csv("pose", records["poses_csv"]) == records["poses"]
    assert from_csv("group", records["groups_csv"]) == records["groups"]
    # One row per pose, one per view of each group (after the header).
    assert records["poses_csv"].count("\n") == 1 + len(records["poses"])
    views = sum(len(g["views"]) for g in records["groups"])
    assert records["groups_csv"].count("\n") == 1 + views
    assert records["poses_csv"].splitlines()[0].startswith("robot,t,index,x,y,z,views,method")


def test_csv_refuses_what_it_cannot_carry() -> None:
    with pytest.raises(ValueError, match="fields CSV does not carry"):
        to_csv("pose", [{"robot": 1, "t": 0.0, "colour": "red"}])
    with pytest.raises(ValueError, match="not a pose CSV"):
        from_csv("pose", "a,b\n1,2\n")


class StoreRuntime:
    """The API's Runtime over a store and nothing else (no live gateway needed)."""

    def __init__(self, store: Store) -> None:
        self.store = store

    def health(self) -> Health:
        raise NotImplementedError("a store-only runtime has no live gateway to report on")

    def nodes(self) -> list[Node]:
        return []

    def nodemap(self) -> NodeMap | None:
        return None

    def measurements(self) -> Measurements:
        return Measurements(nodes=[], ranges=[], vision=[])  # nothing received, like nodes()

    def recompute_nodemap(self, method: str) -> NodeMap:
        raise ValueError("no measurements")

    def nodemap_status(self) -> NodeMapStatus:
        raise NotImplementedError("a store-only runtime computes no node map")

    def predict(self, robot: int) -> PosePrediction | None:
        return None  # a store-only runtime has no tracker

    def cameras(self) -> CamerasDocument | None:
        return None

    def subscribe(self) -> asyncio.Queue[dict[str, Any]]:
        return asyncio.Queue()

    def unsubscribe(self, queue: asyncio.Queue[dict[str, Any]]) -> None:
        pass


@pytest.fixture
def client(records: dict[str, Any], tmp_path: Path) -> TestClient:
    store = Store(tmp_path / "gateway.sqlite")
    for p in records["poses"]:
        store.add_pose(p)
    for g in records["groups"]:
        store.add_group(g)
    store.flush()
    return TestClient(create_app(StoreRuntime(store), token="tok"))


AUTH = {"Authorization": "Bearer tok"}


def test_api_csv_equals_the_json_answers(client: TestClient, records: dict[str, Any]) -> None:
    for path, kind in (
        ("/api/v1/robots/1/poses?limit=1000", "pose"),
        ("/api/v1/robots", "pose"),
        ("/api/v1/robots/1", "pose"),
        ("/api/v1/groups?limit=1000", "group"),
        ("/api/v1/groups?robot=1&since=30", "group"),
    ):
        as_json = client.get(path, headers=AUTH)
        assert as_json.status_code == 200, path
        want = as_json.json()
        want = want if isinstance(want, list) else [want]
        sep = "&" if "?" in path else "?"
        by_query = client.get(f"{path}{sep}format=csv", headers=AUTH)
        by_accept = client.get(path, headers={**AUTH, "Accept": "text/csv"})
        for r in (by_query, by_accept):
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
            assert from_csv(kind, r.text) == want, path
    every = client.get("/api/v1/groups?limit=1000&format=csv", headers=AUTH)
    by_time = sorted(records["groups"], key=lambda g: g["t"])  # the store's order (stable)
    assert from_csv("group", every.text) == by_time[:1000]
    since = [g for g in by_time if g["robot"] == 1 and g["t"] >= 30]
    assert client.get("/api/v1/groups?robot=1&since=30", headers=AUTH).json() == since[:1000]
    # JSON stays the default when a client takes both.
    both = client.get("/api/v1/robots", headers={**AUTH, "Accept": "application/json, text/csv"})
    assert both.headers["content-type"].startswith("application/json")


def test_api_csv_keeps_errors_and_the_token(client: TestClient) -> None:
    assert client.get("/api/v1/robots/1/poses?format=csv").status_code == 401
    missing = client.get("/api/v1/robots/99?format=csv", headers=AUTH)
    assert missing.status_code == 404 and "no pose of robot 99" in missing.json()["detail"]
    assert client.get("/api/v1/groups?limit=0&format=csv", headers=AUTH).status_code == 422


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec = st.lists(finite, min_size=3, max_size=3)


@settings(deadline=None, max_examples=200)
@given(
    st.integers(1, 255),
    finite,
    st.integers(0, 2**31),
    vec,
    st.lists(st.integers(1, 254), max_size=6),
    st.one_of(st.none(), vec),
    st.one_of(st.none(), st.booleans()),
    st.one_of(st.none(), finite),
    st.one_of(st.none(), st.lists(vec, min_size=3, max_size=3)),
)
def test_any_pose_record_round_trips(
    robot: int,
    t: float,
    index: int,
    position: list[float],
    views: list[int],
    tracked: list[float] | None,
    accepted: bool | None,
    latency: float | None,
    covariance: list[list[float]] | None,
) -> None:
    rec = {
        "type": "pose",
        "robot": robot,
        "t": t,
        "index": index,
        "position": position,
        "views": views,
        "method": "rls",
        "reproj_rms_px": latency,
        "tracked": tracked,
        "velocity": None,
        "accepted": accepted,
        "latency_s": latency,
        "revision": 0,
        "provisional": False,
        "covariance": covariance,
    }
    assert from_csv("pose", to_csv("pose", [rec])) == [rec]
