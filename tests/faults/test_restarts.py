"""After `kill -9` and a restart, the gateway never serves a pose of the previous run as current.

Gateway time restarts at 0 with every process, so a first run that lasted longer than the second
has larger `t` everywhere; "latest" by `t` alone would keep answering with the dead run's pose.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

from gateway_process import Coordinator, Gateway
from live_gateway import wait_for


def _stored_poses(db: Path) -> int:
    with sqlite3.connect(db) as conn:
        return int(conn.execute("SELECT COUNT(*) FROM poses").fetchone()[0])


def test_after_kill_9_the_previous_runs_pose_is_never_current(
    coordinator: Coordinator, tmp_path: Path
) -> None:
    gw = Gateway(coordinator, tmp_path)
    try:
        gw.start()
        coordinator.send_reports(0)  # makes the nodes known: the gateway beacons them
        now = coordinator.gateway_ms(at_least=6000)  # a first run of several seconds
        k0 = (now // 1000 + 1) * 1000
        coordinator.send_reports(k0)
        first = wait_for(
            lambda: (p := gw.get("/robots/1")) and p["index"] == k0 // 500 + 1 and p,
            "the first run's poses",
        )
        wait_for(lambda: _stored_poses(gw.db) >= 2, "the first run's poses on disk")
        gw.kill9()

        coordinator.frames()  # what the dead process wrote
        gw.start()
        # Nothing of this run yet: no robot is current, the old pose is history only.
        assert gw.status("/robots/1") == 404
        assert gw.get("/robots") == []
        coordinator.send_reports(0)
        now = coordinator.gateway_ms()
        k1 = (now // 1000 + 1) * 1000
        assert k1 < k0  # the second run's poses have smaller t than the first run's
        coordinator.send_reports(k1)
        second = wait_for(
            lambda: (p := gw.get("/robots/1")) and p["index"] == k1 // 500 + 1 and p,
            "the second run's pose as current",
        )
        assert second["run"] == first["run"] + 1 and second["t"] < first["t"]
        assert second["t_wall"] > first["t_wall"]
        history = gw.get("/robots/1/poses")
        assert history and {p["run"] for p in history} == {second["run"]}
        assert [p["index"] for p in history][:2] == [k1 // 500 + 1, k1 // 500]  # newest first
    finally:
        gw.stop()
