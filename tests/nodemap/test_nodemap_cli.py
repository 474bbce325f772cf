"""`wmsn-gateway calibrate nodes` through the real command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gateway.emulator.grid_world import generate_grid

pytestmark = pytest.mark.slow  # an end-to-end run of real processes


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gateway", "calibrate", "nodes", *args],
        capture_output=True,
        text=True,
        check=False,
    )


@pytest.mark.parametrize("method", ["ours", "thesis"])
def test_writes_a_node_map(tmp_path: Path, method: str) -> None:
    meas = tmp_path / "MEAS.json"
    meas.write_text(json.dumps(generate_grid(0, n=6).measurements()))
    out = tmp_path / "NODEMAP.json"
    proc = _run(str(meas), "--out", str(out), "--method", method)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["method"] == method and doc["frame"] == "relative"
    assert [n["id"] for n in doc["nodes"]] == list(range(1, 37))


def test_bad_field_is_reported(tmp_path: Path) -> None:
    meas = tmp_path / "MEAS.json"
    meas.write_text(json.dumps({"nodes": [1, 2], "ranges": [[1, 2, "far"]]}))
    proc = _run(str(meas), "--out", str(tmp_path / "x.json"))
    assert proc.returncode == 2
    assert "ranges[0][2]: expected a distance in metres" in proc.stderr
