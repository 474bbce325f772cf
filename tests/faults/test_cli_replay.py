"""`wmsn-gateway replay` on what is not a good capture: a JSON or text file, a capture whose
magic is damaged (readable when the rest of its header checks, else refused), a raw dump whose
made-up times defeat clustering; and the capture's latency_timer_ms used like its baud.

Captures come from the real emulator (`emulate --fast`) and are replayed by the real command
in a child process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gateway.io.capture import CaptureWriter, read_capture
from gateway.pipeline_config import for_capture


def _gateway(*args: str | Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "gateway", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 30 s capture of paper-room1 and CAMERAS.json calibrated from its boards."""
    d = tmp_path_factory.mktemp("room")
    cap, obs, cams = d / "room.wcap", d / "OBS.json", d / "CAMERAS.json"
    done = _gateway(
        "emulate", "--fast", "--duration", "30", "--capture", cap, "--calibration-obs", obs
    )
    assert done.returncode == 0, done.stderr
    assert _gateway("calibrate", "cameras", obs, "--out", cams).returncode == 0
    return cap, cams


def _refused(done: subprocess.CompletedProcess[str], *expected: str) -> None:
    err = done.stderr.strip()
    assert done.returncode == 2, (done.returncode, err, done.stdout)
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "replayed" not in done.stdout, done.stdout
    for text in expected:
        assert text in err, (text, err)


@pytest.mark.parametrize(
    ("name", "content"),
    [("poses.json", json.dumps({"robot": 1, "position": [1, 2, 0.7]})), ("notes.txt", "hello\n")],
)
def test_a_file_that_is_not_a_capture_is_one_sentence(
    tmp_path: Path, name: str, content: str
) -> None:
    path = tmp_path / name
    path.write_text(content)
    _refused(_gateway("replay", path), f"cannot read {path}: not a capture", "no XBee API frame")


def test_a_capture_with_a_damaged_magic_is_read_when_its_header_checks(
    tmp_path: Path, room: tuple[Path, Path]
) -> None:
    cap, cams = room
    blob = cap.read_bytes()
    damaged = tmp_path / "magic.wcap"
    damaged.write_bytes(b"\x88" + blob[1:])
    good_groups, bad_groups = tmp_path / "good.jsonl", tmp_path / "bad.jsonl"
    good = _gateway("replay", cap, "--cameras", cams, "--groups", good_groups)
    bad = _gateway("replay", damaged, "--cameras", cams, "--groups", bad_groups)
    assert good.returncode == 0 == bad.returncode, bad.stderr
    notes = bad.stderr.strip().splitlines()
    assert len(notes) == 1 and "the magic is damaged (88 57 43 41" in notes[0], bad.stderr
    assert "(wcap, coarse sync)" in bad.stdout
    assert bad_groups.read_bytes() == good_groups.read_bytes() != b""


def test_a_capture_with_a_damaged_magic_and_header_is_refused(
    tmp_path: Path, room: tuple[Path, Path]
) -> None:
    blob = room[0].read_bytes()
    damaged = tmp_path / "header.wcap"
    damaged.write_bytes(b"\x88" + blob[1:12] + b"\xff" + blob[13:])  # magic and meta length
    _refused(_gateway("replay", damaged), "its magic is damaged", "does not check")


def test_a_raw_dump_whose_made_up_times_defeat_clustering_says_so(
    tmp_path: Path, room: tuple[Path, Path]
) -> None:
    cap, cams = room
    dump = tmp_path / "dump.bin"  # what `cat /dev/ttyUSB0 > dump.bin` keeps of the session
    dump.write_bytes(b"".join(r.data for r in read_capture(cap).records if r.direction == "rx"))
    done = _gateway("replay", dump, "--cameras", cams)
    assert done.returncode == 0, done.stderr
    assert "(raw, " in done.stdout
    notes = [x for x in done.stderr.splitlines() if x.strip()]
    assert len(notes) == 1, done.stderr
    assert "key frames claimed instants too far ahead of their receive times" in notes[0]
    assert "a raw dump has no receive times" in notes[0] and "115200 baud" in notes[0]


def test_replay_takes_the_usb_latency_timer_from_the_capture(
    tmp_path: Path, room: tuple[Path, Path]
) -> None:
    """The same records with latency_timer_ms 16 in the metadata (an FTDI adapter's default)
    replay with the latency model's USB term, so the group times move; with the metadata's
    own 0 they are the original's."""
    cap, _ = room
    original = read_capture(cap)
    copies = {}
    for ms in (0.0, 16.0):
        path = tmp_path / f"latency{ms:g}.wcap"
        with CaptureWriter(path, {**original.meta, "sync": "fine", "latency_timer_ms": ms}) as w:
            for r in original.records:
                w.write(r.direction, r.data, mono_ns=r.mono_ns, wall_ns=r.wall_ns)
        groups = tmp_path / f"groups{ms:g}.jsonl"
        done = _gateway("replay", path, "--groups", groups)
        assert done.returncode == 0, done.stderr
        copies[ms] = [json.loads(x) for x in groups.read_text().splitlines()]
    zero, ftdi = copies[0.0], copies[16.0]
    assert len(zero) == len(ftdi) > 10
    shifts = [
        b["t"] - a["t"]
        for a, b in zip(zero, ftdi, strict=True)
        if a["index"] == b["index"] and a["t"] != b["t"]
    ]
    assert shifts, "the capture's latency_timer_ms changed no group time"


def test_record_keeps_what_replay_needs_in_the_capture(tmp_path: Path) -> None:
    """`record` on a real pty: the capture's metadata holds the API mode and the USB latency
    timer given, which replay reads back (gateway/pipeline_config.py for_capture)."""
    master, slave = os.openpty()
    try:
        out = tmp_path / "rec.wcap"
        args: list[str | Path] = ["record", "--serial", os.ttyname(slave), "--out", out]
        args += ["--duration", "0.5"]
        done = _gateway(*args, "--api-mode", "1", "--latency-timer-ms", "16")
        assert done.returncode == 0, done.stderr
    finally:
        os.close(master)
        os.close(slave)
    meta = read_capture(out).meta
    assert meta["api_mode"] == 1 and meta["latency_timer_ms"] == 16.0 and meta["baud"] == 115200
    setup = for_capture(meta)
    assert setup.api_mode == 1 and setup.config.timesync.usb_latency_timer_ms == 16.0
