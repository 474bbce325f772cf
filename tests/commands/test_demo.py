"""`wmsn-gateway demo` end to end: emulator process on a pty, calibration, live service, poses."""

from __future__ import annotations

import json
import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from live_gateway import free_port

pytestmark = pytest.mark.slow  # an end-to-end run of real processes


def test_demo_produces_poses_close_to_the_emulators_truth(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "gateway", "demo", "--duration", "8", "--seed", "3"]
    cmd += ["--port", str(free_port()), "--workdir", str(tmp_path)]
    cmd += ["--capture-dir", str(tmp_path / "captures")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert re.search(r"emulated XBee coordinator on /dev/pts/\d+", out)
    assert len(re.findall(r"calibrated camera \d+: rms", out)) == 4
    m = re.search(r"summary: 4 nodes, (\d+) reports, (\d+) groups, (\d+) poses", out)
    assert m, out
    poses = int(m.group(3))
    assert poses >= 5
    err = re.search(r"over (\d+) poses: mean ([\d.]+) mm", out)
    assert err, out
    assert int(err.group(1)) >= 5
    assert float(err.group(2)) < 50.0  # the fused positions are of the emulated robot
    # what was printed is what was stored
    with sqlite3.connect(tmp_path / "demo.sqlite") as db:
        assert db.execute("SELECT COUNT(*) FROM poses").fetchone()[0] == poses
    for name in ("OBS.json", "CAMERAS.json", "truth.jsonl"):
        assert (tmp_path / name).stat().st_size > 0

    # The live service's capture, replayed, gives the groups and poses the live run stored:
    # the capture keeps the gateway's own time base, so the pipeline sees the same inputs.
    (capture,) = (tmp_path / "captures").glob("*.wcap")
    groups, poses_out = tmp_path / "groups.jsonl", tmp_path / "poses.jsonl"
    replay = [sys.executable, "-m", "gateway", "replay", str(capture), "--groups", str(groups)]
    replay += ["--cameras", str(tmp_path / "CAMERAS.json"), "--out", str(poses_out)]
    done = subprocess.run(replay, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    with sqlite3.connect(tmp_path / "demo.sqlite") as db:
        # minus the store's own stamps (run, t_wall), which a replay has no store to give
        unstamped = "json_remove(body, '$.run', '$.t_wall')"
        live_groups = [
            json.loads(b) for (b,) in db.execute(f"SELECT {unstamped} FROM groups ORDER BY id")
        ]
        live_poses = [
            json.loads(b) for (b,) in db.execute(f"SELECT {unstamped} FROM poses ORDER BY id")
        ]
    assert [json.loads(line) for line in groups.open()] == live_groups
    assert [json.loads(line) for line in poses_out.open()] == live_poses


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--duration", "-1"], "--duration must be"),
        (["--serial", "/dev/ttyUSB0"], "wmsn-gateway run --serial /dev/ttyUSB0"),
    ],
)
def test_demo_refuses_bad_options_in_one_sentence(args: list[str], message: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "gateway", "demo", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert message in done.stderr
    assert "Traceback" not in done.stderr
