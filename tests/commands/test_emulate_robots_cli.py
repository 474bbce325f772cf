"""`wmsn-gateway emulate` with robots the right-of-way rule cannot keep clear (docs/emulator.md,
"Robots keep clear"): one sentence naming the settings and exit code 2 before the run starts,
in fast mode and on the pty, never a traceback from the middle of a run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SETTINGS = ["robots=2", "trajectory=square", "trajectory_size=0.5", "helmet_radius=0.5"]
SENTENCE = (
    "wmsn-gateway emulate: robots=2 in 1 room, trajectory=square, trajectory_size=0.5, "
    "speed=0.25, helmet_radius=0.5: robot 2 can neither walk on, wait nor back away from robot 1 "
    "at t = 3.185 s: the right-of-way rule keeps robots on their paths and cannot resolve this "
    "meeting (square paths; docs/emulator.md, 'Robots keep clear')\n"
)


@pytest.mark.parametrize("mode", [["--fast", "--duration", "20"], ["--duration", "20"]])
def test_robots_that_cannot_keep_clear_are_refused_before_the_run(
    mode: list[str], tmp_path: Path
) -> None:
    truth, capture = tmp_path / "truth.jsonl", tmp_path / "run.wcap"
    cmd = [sys.executable, "-m", "gateway", "emulate", *mode]
    cmd += ["--truth", str(truth), "--capture", str(capture)]
    for item in SETTINGS:
        cmd += ["--set", item]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert done.stderr == SENTENCE
    assert done.stdout == ""  # no pty path: the run never started
    assert not truth.exists() and not capture.exists()
