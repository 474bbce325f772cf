"""The live node map against the real process: computed by itself, health says from what, a 404
that tells what was received, and POST /api/v1/nodemap without a body.

First the test plays the coordinator on a pty (gateway_process.Coordinator) and sends ranging
and vision reports itself, so what the gateway holds is known exactly; then the real thesis-grid
emulator (5 x 5 nodes via --set grid_n=5, to keep the run short) feeds a gateway that is never
asked for a map. On the code before, the map was never computed without a POST (the waits
below give up), the 404 said "no ranging or vision measurements received" while there were,
and an empty POST was a 422.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from gateway_process import Coordinator, Gateway
from live_gateway import free_port, wait_for

from protocol.messages import RangingEntry, RangingReport, VisionEntry, VisionReport, encode
from protocol.xbee import ReceivePacket

# Three nodes on a right triangle with 3, 4, 5 m sides, and what each sees of the others.
XY = {1: (0.0, 0.0), 2: (3.0, 0.0), 3: (0.0, 4.0)}


def _ranging(node: int, to: list[int], seq: int = 1) -> ReceivePacket:
    entries = tuple(
        RangingEntry(j, round(1000 * float(np.hypot(*np.subtract(XY[j], XY[node]))))) for j in to
    )
    return ReceivePacket(0x0013A20040000000 + node, 0x1000 + node, 0x01, encode(
        RangingReport(node, seq, entries)
    ))  # fmt: skip


def _vision(node: int, seq: int = 1) -> ReceivePacket:
    entries = []
    for j, xy in XY.items():
        if j != node:
            dx, dy = np.subtract(xy, XY[node])
            entries.append(VisionEntry(round(1000 * float(np.hypot(dx, dy))),
                                       round(1e4 * float(np.arctan2(dy, dx)))))  # fmt: skip
    return ReceivePacket(0x0013A20040000000 + node, 0x1000 + node, 0x01, encode(
        VisionReport(node, seq, tuple(entries))
    ))  # fmt: skip


def _health_nodemap(gw: Gateway) -> dict[str, Any]:
    health = gw.get("/health")
    assert health is not None
    status: dict[str, Any] = health["nodemap"]
    return status


def test_the_map_comes_by_itself_and_the_404_says_what_was_received(
    coordinator: Coordinator, tmp_path: Path
) -> None:
    gw = Gateway(coordinator, tmp_path).start()
    try:
        r = httpx.get(gw.base + "/nodemap", timeout=5)
        assert r.status_code == 404
        assert r.json()["detail"] == "no node map yet: no ranging or vision measurements received"

        # Two nodes range each other: received, but too few for a map.
        coordinator.send(_ranging(1, [2]))
        coordinator.send(_ranging(2, [1]))
        coordinator.send(_vision(1))
        wait_for(lambda: _health_nodemap(gw)["received"]["ranged_nodes"] == 2, "two ranged nodes")
        r = httpx.get(gw.base + "/nodemap", timeout=5)
        assert r.status_code == 404
        detail = r.json()["detail"]
        assert "no ranging or vision measurements received" not in detail
        assert "received ranges of 1 node pairs from 2 nodes and 2 vision sightings" in detail
        assert detail.endswith("a map needs ranges from at least 3 nodes")
        # An empty POST is a request with the defaults: here refused for the same reason.
        r = httpx.post(gw.base + "/nodemap", timeout=30)
        assert r.status_code == 409, r.text
        assert r.json()["detail"] == (
            "not enough ranging measurements for a node map: ranges from 2 nodes received, "
            "at least 3 needed"
        )

        # The third node: the gateway computes the map without being asked.
        coordinator.send(_ranging(3, [1, 2]))
        coordinator.send(_vision(2))
        coordinator.send(_vision(3))
        served = wait_for(lambda: gw.get("/nodemap"), "a node map computed by itself")
        assert sorted(n["id"] for n in served["nodes"]) == [1, 2, 3]
        status = _health_nodemap(gw)
        assert status["auto"] and status["trigger"] == "auto" and status["method"] == "ours"
        assert status["computations"] == 1 and status["failures"] == 0
        assert status["computed_at_s"] is not None and status["computed_utc"] is not None
        assert status["computed_from"]["ranged_nodes"] == 3
        assert status["computed_from"]["ranged_pairs"] == 3
        assert status["computed_from"]["sightings"] == 6

        # POST with no body at all (no JSON, no content type) recomputes it.
        r = httpx.post(gw.base + "/nodemap", timeout=30)
        assert r.status_code == 200, r.text
        assert r.json()["method"] == "ours"
        status = _health_nodemap(gw)
        assert status["trigger"] == "request" and status["computations"] == 2
        assert gw.get("/nodemap") == r.json()
    finally:
        assert gw.stop() == 0, gw.log_text()


def _kabsch_error(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Per-node distance after the best rotation + translation (no reflection)."""
    a, b = est - est.mean(0), true - true.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.diag([1.0, np.sign(np.linalg.det(u @ vt))])
    return np.asarray(np.linalg.norm(a @ (u @ d @ vt) - b, axis=1))


def test_thesis_grid_gets_a_node_map_without_being_asked(tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    emu_cmd = [sys.executable, "-m", "gateway", "emulate", "--scenario", "thesis-grid"]
    emu_cmd += ["--set", "grid_n=5", "--truth", str(truth), "--exit-with-parent"]
    emu = subprocess.Popen(emu_cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert emu.stdout is not None
    pty = emu.stdout.readline().strip()
    assert pty.startswith("/dev/"), pty
    port = free_port()
    base = f"http://127.0.0.1:{port}/api/v1"
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", pty, "--port", str(port)]
    cmd += ["--db", str(tmp_path / "gw.sqlite3")]
    log = (tmp_path / "gateway.log").open("w")
    gw = subprocess.Popen(cmd, stdout=log, stderr=log, text=True)

    def complete_map() -> dict[str, Any] | None:
        with contextlib.suppress(httpx.TransportError):
            r = httpx.get(base + "/nodemap", timeout=5)
            nodes = r.json()["nodes"] if r.status_code == 200 else []
            if len(nodes) == 25 and all(n["position"] for n in nodes):
                return dict(r.json())
        return None

    try:
        # Nodes first report within their 10 s period; a map is computed at most every 10 s.
        # A bound of 60 s for what takes 11-25 s (a loaded machine), not a timed assertion.
        deadline = time.monotonic() + 60.0
        served = complete_map()
        while served is None and time.monotonic() < deadline:
            time.sleep(0.5)
            served = complete_map()
        assert served is not None, "no node map of all 25 nodes within 60 s, never asked for"
        health = httpx.get(base + "/health", timeout=5).json()["nodemap"]
    finally:
        gw.terminate()
        gw.wait(timeout=20)
        emu.terminate()
        emu.wait(timeout=10)
        log.close()
    assert gw.returncode == 0, (tmp_path / "gateway.log").read_text()[-3000:]
    assert health["trigger"] == "auto" and health["method"] == "ours"
    assert health["computed_from"]["nodes"] == 25 and health["last_error"] is None
    true_pos = {}
    for line in truth.open():
        rec = json.loads(line)
        if rec["type"] == "node":
            true_pos[rec["node"]] = rec["position"][:2]
    ids = [n["id"] for n in served["nodes"]]
    est = np.array([n["position"] for n in served["nodes"]], dtype=float)
    err = _kabsch_error(est, np.array([true_pos[i] for i in ids], dtype=float))
    assert err.max() < 0.5, err  # thesis-grid spacing r = 1 m: every node within r/2
