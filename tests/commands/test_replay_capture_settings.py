"""`replay` runs the pipeline the capture was recorded with: its baud, API mode and sync mode.

Captures come from `emulate --fast` (the real emulator, with its ground truth); the replayed
group times are compared with the emulator's true sampling instants, which no gateway code
computes.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest

from gateway.cli import main
from gateway.io.capture import read_capture


def _emulate(tmp_path: Path, name: str, *args: str) -> tuple[Path, Path]:
    cap, truth = tmp_path / f"{name}.wcap", tmp_path / f"{name}.truth.jsonl"
    cmd = ["emulate", "--scenario", "paper-room1", "--fast", "--duration", "40", "--seed", "2"]
    assert main([*cmd, *args, "--capture", str(cap), "--truth", str(truth)]) == 0
    return cap, truth


def _group_errors_ms(groups: Path, truth: Path) -> list[float]:
    """|t_est - true instant| of every view of every group from 20 s on (after the clock
    models have their first pairs)."""
    true_s = {
        (r["node"], r["index"]): r["t_true"]
        for r in map(json.loads, truth.read_text().splitlines())
        if r["type"] == "keyframe"
    }
    errors = []
    for line in groups.read_text().splitlines():
        g = json.loads(line)
        if g["t"] < 20.0:
            continue
        for v in g["views"]:
            key = (v["node"], g["index"])
            if key in true_s:
                errors.append(abs(v["t_est"] - true_s[key]) * 1000.0)
    return errors


def test_a_9600_baud_capture_replays_at_its_own_baud(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The latency model's UART times come from the capture's baud: at 9600 baud a beacon
    frame takes about 10.5 ms more on the wire than at 115200, which a replay at the default
    baud would put into every estimate."""
    cap, truth = _emulate(tmp_path, "slow", "--sync", "fine", "--baud", "9600")
    assert read_capture(cap).meta["baud"] == 9600
    groups = tmp_path / "groups.jsonl"
    assert main(["replay", str(cap), "--groups", str(groups)]) == 0
    capsys.readouterr()
    errors = _group_errors_ms(groups, truth)
    assert len(errors) >= 80
    assert statistics.fmean(errors) <= 1.5, statistics.fmean(errors)


def test_replay_takes_the_sync_mode_from_the_capture_unless_told(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cap, _ = _emulate(tmp_path, "coarse")  # paper-room1 runs the paper's coarse sync
    assert read_capture(cap).meta["sync"] == "coarse"
    default, coarse, fine = (tmp_path / f"{k}.jsonl" for k in ("default", "coarse", "fine"))
    assert main(["replay", str(cap), "--groups", str(default)]) == 0
    out = capsys.readouterr()
    assert "coarse sync" in out.out and "note:" not in out.err
    assert main(["replay", str(cap), "--groups", str(coarse), "--sync", "coarse"]) == 0
    assert main(["replay", str(cap), "--groups", str(fine), "--sync", "fine"]) == 0
    out = capsys.readouterr()
    assert "the capture's nodes ran coarse sync and the gateway replays in fine mode" in out.err
    assert default.read_bytes() == coarse.read_bytes() != fine.read_bytes()
