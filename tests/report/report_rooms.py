"""The emulated room of the report tests (a module of its own, not conftest.py: every test
folder has a conftest module, so `from conftest import` is ambiguous across folders)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gateway.cli import main


@dataclass(frozen=True)
class Room:
    capture: Path
    truth: Path
    cameras: Path
    obs: Path


def make_room1(d: Path) -> Room:
    """A 120 s paper-room1 run (seed 3): capture, truth, boards and cameras calibrated from
    them, made with the real commands."""
    cap, truth, obs, cams = d / "cap.wcap", d / "truth.jsonl", d / "obs.json", d / "cams.json"
    args = ["emulate", "--scenario", "paper-room1", "--fast", "--duration", "120", "--seed", "3"]
    args += ["--capture", str(cap), "--truth", str(truth), "--calibration-obs", str(obs)]
    assert main(args) == 0
    assert main(["calibrate", "cameras", str(obs), "--out", str(cams)]) == 0
    return Room(cap, truth, cams, obs)
