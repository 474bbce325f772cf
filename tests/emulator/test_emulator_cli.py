"""The command line: emulate, record, replay (byte-identical replays, damaged files), --help everywhere.

Commands run in process through `gateway.cli.main` (the same code as the installed
`wmsn-gateway`), except one real `wmsn-gateway emulate` subprocess whose first stdout line must
be a pty that pyserial opens.
"""

from __future__ import annotations

import csv
import io
import os
import re
import signal
import subprocess
import sys
import threading
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
import serial
from emu_live import SEED, FastRun, HeldLink

from gateway.cli import main
from gateway.commands import COMMAND_MODULES
from gateway.emulator.engine import Emulator
from gateway.emulator.pty import run_pty
from gateway.emulator.scenarios import scenario
from gateway.io.capture import CaptureWriter, read_capture
from gateway.io.serial import describe_ports
from protocol import messages as M
from protocol import xbee as X

REPO = Path(__file__).resolve().parents[2]


def _replay(capsys: pytest.CaptureFixture[str], path: Path, groups: Path) -> tuple[int, str, str]:
    code = main(["replay", str(path), "--groups", str(groups), "--sync", "coarse"])
    out, err = capsys.readouterr()
    return code, out, err


def _counts(summary: str) -> tuple[int, int, int]:
    m = re.search(r"(\d+) frames in, (\d+) out, (\d+) reports", summary)
    assert m is not None, summary
    return int(m[1]), int(m[2]), int(m[3])


@pytest.mark.parametrize("command", COMMAND_MODULES)
def test_help_on_every_command(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: wmsn-gateway {command}")
    assert "--help" in out


def test_top_level_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert all(c in out for c in COMMAND_MODULES)


def test_record_on_a_missing_port_says_so_and_lists_the_ports_that_exist(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["record", "--serial", "/dev/ttyNOPE9", "--out", str(tmp_path / "x.wcap")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1  # one sentence
    assert err.startswith("wmsn-gateway record: cannot open serial port '/dev/ttyNOPE9'")
    assert err.rstrip().endswith(describe_ports())  # the real serial.tools.list_ports listing
    assert not (tmp_path / "x.wcap").exists()


def test_emulate_with_an_unknown_parameter_is_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["emulate", "--fast", "--duration", "1", "--set", "speeed=1"])
    err = capsys.readouterr().err
    assert code == 2
    assert "unknown scenario parameter 'speeed'" in err and err.count("\n") == 1


def test_record_writes_a_capture_of_a_live_pty(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`record` on the emulator's pty, while the emulator captures its own side of the port.

    Both are captures of one byte stream: what `record` read must appear, in one piece, in
    what the emulator wrote (it may miss the start: opening a port flushes its input).
    """
    emu = Emulator(scenario("paper-room1"), seed=SEED)
    link = HeldLink()
    own = tmp_path / "emulator_side.wcap"
    with CaptureWriter(own, {"source": "emulator"}) as cap_own:
        runner = threading.Thread(
            target=run_pty,
            args=(emu, 3.0),
            kwargs={"link": link, "out": io.StringIO(), "capture": cap_own},
        )
        runner.start()
        out = tmp_path / "live.wcap"
        try:
            code = main(["record", "--serial", link.path, "--out", str(out), "--duration", "2.5"])
        finally:
            runner.join()
            link.really_close()
    assert code == 0
    cap = read_capture(out)
    assert cap.damage is None and cap.meta["port"] == link.path
    assert {r.direction for r in cap.records} == {"rx"}
    monos = [r.mono_ns for r in cap.records]
    assert monos == sorted(monos)
    recorded = b"".join(r.data for r in cap.records)
    frames = list(X.FrameDecoder(2).feed(recorded))
    rx = [M.decode(f.data) for f in frames if isinstance(f, X.ReceivePacket)]
    assert any(isinstance(m, M.NodeStatus) for m in rx)
    assert "recorded" in capsys.readouterr().err
    emitted = b"".join(r.data for r in read_capture(own).records if r.direction == "rx")
    assert len(recorded) > 500 and recorded in emitted


def test_emulate_prints_a_pty_path_that_pyserial_opens(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "gateway", "emulate", "--scenario", "paper-room1", "--seed", "3"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().decode().strip()
        assert path.startswith("/dev/")
        dec = X.FrameDecoder(2)
        got: list[X.Frame] = []
        with serial.Serial(path, 115200, timeout=0.2) as port:
            for _ in range(200):  # at most 40 s; the first report comes within 3 s
                got += dec.feed(port.read(512))
                if any(isinstance(f, X.ReceivePacket) for f in got):
                    break
        rx = [f for f in got if isinstance(f, X.ReceivePacket)]
        assert rx and isinstance(M.decode(rx[0].data), M.NodeStatus | M.DetectionReport)
    finally:
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=30)
    assert code == 0


def test_fast_capture_then_replay_twice_is_byte_identical(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Must hold 2: `emulate --fast --capture`, then `replay` twice, gives identical outputs."""
    cap = tmp_path / "a.wcap"
    args = ["emulate", "--fast", "--duration", "20", "--seed", str(SEED), "--capture", str(cap)]
    assert main(args) == 0
    again = tmp_path / "b.wcap"
    assert main([*args[:-1], str(again)]) == 0
    assert cap.read_bytes() == again.read_bytes()  # the capture itself is a function of the seed
    capsys.readouterr()
    g1, g2 = tmp_path / "g1.jsonl", tmp_path / "g2.jsonl"
    c1, out1, _ = _replay(capsys, cap, g1)
    c2, out2, _ = _replay(capsys, cap, g2)
    assert (c1, c2) == (0, 0)
    assert out1 == out2
    assert g1.read_bytes() == g2.read_bytes()
    assert g1.read_text().count('"type":"group"') >= 20


def _record_offsets(path: Path) -> list[int]:
    """Byte offset of every record (format in docs/emulator.md): header, then records."""
    blob = path.read_bytes()
    meta_len = int.from_bytes(blob[10:14], "big")
    pos = 8 + 2 + 4 + meta_len + 4
    offsets = []
    while pos < len(blob):
        offsets.append(pos)
        pos += 21 + int.from_bytes(blob[pos + 1 : pos + 5], "big") + 4
    return offsets


def _rewrite(src: Path, dst: Path, keep: list[int]) -> None:
    cap = read_capture(src)
    with CaptureWriter(dst, cap.meta) as w:
        for k in keep:
            r = cap.records[k]
            w.write(r.direction, r.data, r.mono_ns, r.wall_ns)


def test_truncated_capture_replays_its_whole_records_and_says_where_it_was_cut(
    tmp_path: Path, fast_capture: FastRun, capsys: pytest.CaptureFixture[str]
) -> None:
    """Must hold 4 (cut): the output equals that of a clean capture of the intact records."""
    offsets = _record_offsets(fast_capture.path)
    k = len(offsets) // 2
    cut = tmp_path / "cut.wcap"
    cut.write_bytes(fast_capture.path.read_bytes()[: offsets[k] + 13])  # inside record k
    clean = tmp_path / "clean.wcap"
    _rewrite(fast_capture.path, clean, list(range(k)))
    code, out, err = _replay(capsys, cut, tmp_path / "g_cut.jsonl")
    assert code == 0
    assert f"damaged at byte {offsets[k]} (record {k}): truncated" in err
    _, out_clean, err_clean = _replay(capsys, clean, tmp_path / "g_clean.jsonl")
    assert err_clean == ""
    assert out == out_clean
    assert (tmp_path / "g_cut.jsonl").read_bytes() == (tmp_path / "g_clean.jsonl").read_bytes()
    assert _counts(out)[2] > 0


def test_corrupted_capture_replays_around_the_damage_and_says_where_it_starts(
    tmp_path: Path, fast_capture: FastRun, capsys: pytest.CaptureFixture[str]
) -> None:
    """Must hold 4 (corrupted byte): only the record it hits is lost; the reader resyncs."""
    offsets = _record_offsets(fast_capture.path)
    k = len(offsets) // 3
    blob = bytearray(fast_capture.path.read_bytes())
    blob[offsets[k] + 25] ^= 0x5A  # a data byte of record k
    bad = tmp_path / "bad.wcap"
    bad.write_bytes(bytes(blob))
    clean = tmp_path / "clean.wcap"
    _rewrite(fast_capture.path, clean, [i for i in range(len(offsets)) if i != k])
    code, out, err = _replay(capsys, bad, tmp_path / "g_bad.jsonl")
    assert code == 0
    assert f"damaged at byte {offsets[k]} (record {k}): record CRC mismatch" in err
    _, out_clean, _ = _replay(capsys, clean, tmp_path / "g_clean.jsonl")
    assert out == out_clean
    assert (tmp_path / "g_bad.jsonl").read_bytes() == (tmp_path / "g_clean.jsonl").read_bytes()


def test_replay_of_a_missing_or_foreign_file_is_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["replay", str(tmp_path / "none.wcap")])
    err = capsys.readouterr().err
    assert code == 2 and "cannot read" in err and err.count("\n") == 1


def test_raw_dump_replays_the_same_frames_as_the_capture_it_came_from(
    tmp_path: Path, fast_capture: FastRun, capsys: pytest.CaptureFixture[str]
) -> None:
    cap = read_capture(fast_capture.path)
    dump = tmp_path / "dump.bin"  # what `cat /dev/ttyUSB0 > dump.bin` would have kept
    dump.write_bytes(b"".join(r.data for r in cap.records if r.direction == "rx"))
    code, out, err = _replay(capsys, dump, tmp_path / "g_raw.jsonl")
    # The frames are the same; the groups are not (a dump has no receive times), and replay
    # says so in one sentence on stderr (tests/faults/test_cli_replay.py checks that sentence).
    assert code == 0
    assert err == "" or (err.count("\n") == 1 and "a raw dump has no receive times" in err)
    assert "(raw," in out
    _, out_wcap, _ = _replay(capsys, fast_capture.path, tmp_path / "g_wcap.jsonl")
    rx_in, _, reports = _counts(out_wcap)
    assert _counts(out) == (rx_in, 0, reports)  # no tx side in a dump


def test_xctu_console_log_replays_both_directions(
    tmp_path: Path, fast_capture: FastRun, capsys: pytest.CaptureFixture[str]
) -> None:
    cap = read_capture(fast_capture.path)
    log = tmp_path / "console.csv"
    start = datetime(2024, 3, 1, 10, 0, tzinfo=timezone.utc)  # noqa: UP017
    with log.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["Date time", "Index", "Type", "Data"])
        for i, r in enumerate(cap.records, start=1):
            when = start + timedelta(microseconds=r.mono_ns // 1000)
            stamp = when.strftime("%Y-%m-%d %H:%M:%S.") + f"{when.microsecond // 1000:03d}"
            kind = "RECV" if r.direction == "rx" else "SENT"
            w.writerow([stamp, i, kind, " ".join(f"{b:02X}" for b in r.data)])
    code, out, err = _replay(capsys, log, tmp_path / "g_xctu.jsonl")
    assert code == 0 and err == ""
    assert "(xctu," in out
    _, out_wcap, _ = _replay(capsys, fast_capture.path, tmp_path / "g_wcap.jsonl")
    assert _counts(out) == _counts(out_wcap)
    assert (tmp_path / "g_xctu.jsonl").read_text().count('"type":"group"') >= 20
