"""The live node map: the thesis-grid emulator on a pty, the gateway keeps the nodes' ranging and
vision reports, and POST /api/v1/nodemap computes the map from them on request."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from live_gateway import free_port
from test_api_models import matches_schema, response_schema

from gateway.emulator.process import EmulatorProcess

pytestmark = pytest.mark.slow  # an end-to-end run of real processes


def _rigid_mse(est: np.ndarray, true: np.ndarray) -> float:
    """Mean squared error after the best rotation/reflection + translation (Procrustes)."""
    a, b = est - est.mean(0), true - true.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    return float(np.mean(np.sum((a @ (u @ vt) - b) ** 2, axis=1)))


def test_live_node_map_from_the_nodes_reports_matches_the_grid(tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    emu = EmulatorProcess("thesis-grid", 2, 2, 115200, "fine", truth=truth)
    port = free_port()
    cmd = [sys.executable, "-m", "gateway", "run", "--serial", emu.path, "--port", str(port)]
    cmd += ["--db", str(tmp_path / "gw.sqlite3")]
    gw = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}/api/v1"
    try:
        maps: dict[str, dict[str, object]] = {}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(maps) < 2:
            time.sleep(1.0)
            for method in ("ours", "thesis"):
                with contextlib.suppress(httpx.TransportError):
                    r = httpx.post(base + "/nodemap", json={"method": method}, timeout=30)
                    if r.status_code == 200 and len(r.json()["nodes"]) == 100:
                        maps[method] = r.json()
        assert set(maps) == {"ours", "thesis"}, "no complete node map within 60 s"
        # the last map computed is the one served and kept
        served = httpx.get(base + "/nodemap", timeout=5).json()
        assert served["method"] == "thesis" and served == maps["thesis"]
        spec = httpx.get(f"http://127.0.0.1:{port}/openapi.json", timeout=5).json()
        for method in ("get", "post"):  # every field the node map has is declared
            matches_schema(served, response_schema(spec, "/api/v1/nodemap", method), spec, method)
    finally:
        gw.send_signal(signal.SIGTERM)
        _, err = gw.communicate(timeout=20)
        emu.close()
    assert gw.returncode == 0, err

    true_pos = {}
    for line in truth.open():
        rec = json.loads(line)
        if rec["type"] == "node":
            true_pos[rec["node"]] = rec["position"][:2]
    spacing = 1.0  # thesis-grid: grid_spacing r = 1 m; positions are in metres
    for method, bound in (("ours", 0.002), ("thesis", 0.05)):
        nodes = maps[method]["nodes"]
        assert isinstance(nodes, list)
        ids = [n["id"] for n in nodes]
        est = np.array([n["position"] for n in nodes], dtype=float)
        mse = _rigid_mse(est, np.array([true_pos[i] for i in ids], dtype=float))
        assert mse / spacing**2 < bound, (method, mse)
