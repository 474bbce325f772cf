"""The capture format: round trip, cut and corrupted files, raw dumps and XCTU logs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import pytest

from gateway.io.capture import MAGIC, CaptureError, CaptureRecord, CaptureWriter, read_capture

RECORDS = [
    CaptureRecord("rx", 1_000, 5_000, b"\x7e\x00\x02\x8a\x06\x6f"),
    CaptureRecord("tx", 2_000, 6_000, b"\x7e\x00\x04\x08\x01\x4d\x59\x50"),
    CaptureRecord("rx", 3_000, 7_000, bytes(range(256))),
    CaptureRecord("rx", 4_000, 8_000, b""),
]


def _write(path: Path, records: list[CaptureRecord] = RECORDS) -> list[int]:
    """Write records; returns the byte offset at which each record starts."""
    offsets = []
    with CaptureWriter(path, {"api_mode": 2}) as w:
        for r in records:
            offsets.append(path.stat().st_size)
            w.write(r.direction, r.data, r.mono_ns, r.wall_ns)
    return offsets


def test_round_trip_keeps_every_field_and_the_metadata(tmp_path: Path) -> None:
    p = tmp_path / "a.wcap"
    _write(p)
    cap = read_capture(p)
    assert cap.format == "wcap"
    assert cap.records == RECORDS
    assert cap.damage is None
    assert cap.meta == {"api_mode": 2}
    assert p.read_bytes().startswith(MAGIC)


def test_each_record_is_on_disk_as_soon_as_write_returns(tmp_path: Path) -> None:
    p = tmp_path / "a.wcap"
    w = CaptureWriter(p)
    w.write("rx", b"abc", 1, 2)
    # Read through a second file object while the writer is still open.
    assert read_capture(p).records == [CaptureRecord("rx", 1, 2, b"abc")]
    w.close()


@pytest.mark.parametrize("cut", [1, 5, 20, 21, 25])
def test_truncated_capture_reads_whole_records_and_says_where_the_cut_is(
    tmp_path: Path, cut: int
) -> None:
    p = tmp_path / "a.wcap"
    offsets = _write(p)
    blob = p.read_bytes()
    end = offsets[2] + cut  # inside record 2
    p.write_bytes(blob[:end])
    cap = read_capture(p)
    assert cap.records == RECORDS[:2]
    assert cap.damage is not None
    assert cap.damage.offset == offsets[2]
    assert cap.damage.record_index == 2
    assert cap.damage.reason.startswith("truncated")


def test_corrupted_byte_loses_only_its_record_and_reports_its_offset(tmp_path: Path) -> None:
    p = tmp_path / "a.wcap"
    offsets = _write(p)
    blob = bytearray(p.read_bytes())
    blob[offsets[1] + 25] ^= 0xFF  # a data byte of record 1
    p.write_bytes(bytes(blob))
    cap = read_capture(p)
    assert cap.damage is not None
    assert (cap.damage.offset, cap.damage.record_index) == (offsets[1], 1)
    assert cap.damage.reason == "record CRC mismatch"
    assert cap.records == [RECORDS[0], RECORDS[2], RECORDS[3]]


def test_corrupted_header_is_an_error_not_an_empty_capture(tmp_path: Path) -> None:
    p = tmp_path / "a.wcap"
    _write(p)
    blob = bytearray(p.read_bytes())
    blob[len(MAGIC) + 1] ^= 0x01
    p.write_bytes(bytes(blob))
    with pytest.raises(CaptureError, match="header"):
        read_capture(p)


def test_capture_killed_with_sigkill_replays_up_to_its_last_whole_record(tmp_path: Path) -> None:
    p = tmp_path / "killed.wcap"
    script = textwrap.dedent(
        f"""
        import sys
        from gateway.io.capture import CaptureWriter
        w = CaptureWriter({str(p)!r})
        for i in range(1000000):
            w.write("rx", bytes([i % 256]) * 37, i, i)
            if i == 200:
                print("ready", flush=True)
        """
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, env=env)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == b"ready"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    cap = read_capture(p)
    n = len(cap.records)
    assert n > 200
    assert [r.mono_ns for r in cap.records] == list(range(n))
    assert all(r.data == bytes([i % 256]) * 37 for i, r in enumerate(cap.records))
    # Either the kill fell between records or the tail is a partial record, reported as such.
    if cap.damage is not None:
        assert cap.damage.record_index == n
        assert cap.damage.reason.startswith("truncated")


def test_raw_dump_is_split_at_frame_delimiters_and_timed_from_the_baud(tmp_path: Path) -> None:
    p = tmp_path / "dump.bin"
    a = bytes.fromhex("7E0002 8A06 6F".replace(" ", ""))
    b = bytes.fromhex("7E00058801 4E4900DF".replace(" ", ""))
    p.write_bytes(b"\x00\x01" + a + b)
    cap = read_capture(p, baud=9600)
    assert cap.format == "raw"
    assert [r.data for r in cap.records] == [b"\x00\x01", a, b]
    assert {r.direction for r in cap.records} == {"rx"}
    # 10 bits per byte at 9600 baud: a record is stamped when its last byte is in.
    assert [r.mono_ns for r in cap.records] == [
        2 * 10 * 10**9 // 9600,
        8 * 10 * 10**9 // 9600,
        17 * 10 * 10**9 // 9600,
    ]


def test_xctu_console_log_gives_directions_hex_and_times(tmp_path: Path) -> None:
    p = tmp_path / "xctu.csv"
    p.write_text(
        "Date time,Index,Type,Data\n"
        "2024-03-01 10:00:00.000,1,SENT,7E 00 04 08 01 41 50 65\n"
        "2024-03-01 10:00:00.250,2,RECV,7E000688014150000266\n"
    )
    cap = read_capture(p)
    assert cap.format == "xctu"
    assert [(r.direction, r.mono_ns, r.data.hex()) for r in cap.records] == [
        ("tx", 0, "7e000408014150" + "65"),
        ("rx", 250_000_000, "7e000688014150000266"),
    ]
    assert cap.records[0].wall_ns == 1709287200 * 10**9


def test_record_crc_is_zlib_crc32_of_the_record_bytes(tmp_path: Path) -> None:
    p = tmp_path / "a.wcap"
    offsets = _write(p, RECORDS[:1])
    blob = p.read_bytes()
    rec = blob[offsets[0] : -4]
    assert int.from_bytes(blob[-4:], "big") == zlib.crc32(rec)
    assert rec[0] == 1 and int.from_bytes(rec[1:5], "big") == len(RECORDS[0].data)


def test_xctu_log_with_session_record_and_unescaped_frames_is_read_in_ap1(tmp_path: Path) -> None:
    """Digi's documented layout: a session record, then data records (one frame each).

    The 0x90 here carries 0x7D and 0x11 bytes unescaped: an AP=2 decoder would misread it, so
    the reader must say api_mode 1 even though the session is API2.
    """
    from protocol import xbee as X

    rx = X.ReceivePacket(0x0013A20040A00001, 0x7D11, 0x01, b"\x7d\x11\x13\x7e")
    wire = X.encode_frame(rx, api_mode=1)
    p = tmp_path / "session.csv"
    p.write_text(
        '02-05-2015 11:44:56.017,-,API2,"A,0013A2004031A8D7,ZigBee Coordinator API,21A7,'
        'COM4 - 115200/8/N/1/N,0"\n'
        "02-05-2015 11:44:58.857,0,SENT,7E000408764944F4\n"
        f"13-05-2015 11:44:59.000,1,RECV,{wire.hex().upper()}\n"
    )
    cap = read_capture(p)
    assert cap.format == "xctu" and cap.damage is None
    assert cap.meta["api_mode"] == 1 and cap.meta["xctu_session"] == "API2"
    assert list(X.FrameDecoder(1).feed(cap.records[1].data)) == [rx]
    # one day-first format for the whole file: 13-05 is the 13th of May, 11 days later
    assert cap.records[1].mono_ns == 11 * 86400 * 10**9 + 143_000_000


def test_xctu_line_that_is_not_hex_is_reported_and_skipped(tmp_path: Path) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(
        "2024-03-01 10:00:00.000,1,RECV,7E0002 8A06 6F\n"
        "2024-03-01 10:00:00.100,2,RECV,7E00ZZ\n"
        "2024-03-01 10:00:00.200,3,RECV,7E00028A066F\n"
    )
    cap = read_capture(p)
    assert len(cap.records) == 2
    assert cap.damage is not None and cap.damage.record_index == 1
    assert cap.damage.offset == len("2024-03-01 10:00:00.000,1,RECV,7E0002 8A06 6F\n")
    assert "line 2: not hex" in cap.damage.reason


def test_tick_records_round_trip_and_carry_no_data(tmp_path: Path) -> None:
    p = tmp_path / "t.wcap"
    with CaptureWriter(p, {}) as w:
        w.write("tick", b"", 100, 200)
        w.write("rx", b"\x7e", 150, 250)
        with pytest.raises(ValueError, match="no data"):
            w.write("tick", b"x", 300, 400)
    cap = read_capture(p)
    assert [(r.direction, r.mono_ns, r.data) for r in cap.records] == [
        ("tick", 100, b""),
        ("rx", 150, b"\x7e"),
    ]
    assert cap.damage is None
