"""Fixtures of the report tests: one emulated 120 s paper-room1 run (capture, truth, cameras
calibrated from its boards), made once per session with the real commands."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from gateway.cli import main


@dataclass(frozen=True)
class Room:
    capture: Path
    truth: Path
    cameras: Path
    obs: Path


@pytest.fixture(scope="session")
def room1(tmp_path_factory: pytest.TempPathFactory) -> Room:
    d = tmp_path_factory.mktemp("room1")
    cap, truth, obs, cams = d / "cap.wcap", d / "truth.jsonl", d / "obs.json", d / "cams.json"
    args = ["emulate", "--scenario", "paper-room1", "--fast", "--duration", "120", "--seed", "3"]
    args += ["--capture", str(cap), "--truth", str(truth), "--calibration-obs", str(obs)]
    assert main(args) == 0
    assert main(["calibrate", "cameras", str(obs), "--out", str(cams)]) == 0
    return Room(cap, truth, cams, obs)
