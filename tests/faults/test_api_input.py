"""Numbers in paths and queries that the store cannot hold, against the real gateway: each is a
422 naming the parameter, never a 500 (SQLite's OverflowError beyond int64) nor a silent 200
(since=nan)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from gateway_process import Coordinator, Gateway


@pytest.fixture(scope="module")
def gateway(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Gateway]:
    coordinator = Coordinator()
    gw = Gateway(coordinator, tmp_path_factory.mktemp("api_input")).start()
    yield gw
    gw.stop()
    coordinator.close()


@pytest.mark.parametrize(
    ("path", "param"),
    [
        ("/robots/99999999999999999999999", "robot"),
        ("/robots/9223372036854775808/poses", "robot"),
        ("/robots/0", "robot"),
        ("/robots/1/poses?since=nan", "since"),
        ("/robots/1/poses?until=inf", "until"),
        ("/robots/1/poses?since=-Infinity", "since"),
        ("/nodes/300", "node"),
    ],
)
def test_out_of_range_numbers_are_422_naming_the_parameter(
    gateway: Gateway, path: str, param: str
) -> None:
    r = httpx.get(gateway.base + path, timeout=5.0)
    assert r.status_code == 422, r.text
    assert [e["loc"][-1] for e in r.json()["detail"]] == [param]


def test_numbers_in_range_still_answer(gateway: Gateway) -> None:
    assert httpx.get(gateway.base + "/robots/1/poses?since=1.5&until=2", timeout=5.0).json() == []
    assert gateway.status("/robots/2147483647") == 404  # in range, no pose yet


def test_an_empty_token_is_refused_at_start(tmp_path: Path) -> None:
    # An empty token compared equal to a missing ?token=, so the WebSocket was open to all.
    import os
    import subprocess
    import sys

    env = {**os.environ, "WMSN_HTTP__TOKEN": ""}
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", "/dev/null"]
    cmd += ["--db", str(tmp_path / "gw.sqlite3")]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert "http.token" in line and "at least 1 character" in line
