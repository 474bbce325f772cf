"""Capture files: every chunk read from and written to the serial port, with times.

What it is for: a live session (`wmsn-gateway record`, the service's journal) or an emulated one
(`wmsn-gateway emulate --fast --capture`) is written as a capture, and `wmsn-gateway replay`
feeds it through the same pipeline with the recorded receive times. The format is documented in
docs/emulator.md ("Capture format"); in short::

    header : magic b"\\x89WCAP\\r\\n\\x1a" | version u16 | meta_len u32 | meta (JSON) | crc32 u32
    record : direction u8 (1 rx, 2 tx, 3 tick) | length u32 | mono_ns i64 | wall_ns i64 | data
             | crc32 u32

A tick record (no data) is the live service's timer driving its pipeline at mono_ns; replay
ticks exactly there when a capture has them, so it repeats the live run step for step.

Big-endian; each CRC-32 (zlib) covers every byte of its header or record before it.

Guarantees: the writer appends one whole record per `write` (or none: a full disk pauses it,
see CaptureWriter), so a capture cut by a
crash or `kill -9` holds every record written before the cut, and at most one partial record at
its end. The reader never raises on damaged content: it returns every record whose CRC checks,
stops trusting bytes at the first bad one, says where (`CaptureDamage`: byte offset, index of the
record that would have come next, reason), and then looks for the next intact record so a
corrupted byte in the middle loses only the records it touches. A resynchronisation candidate
must pass its CRC-32, so a false resync needs a 1 in 4 billion accident.

Also read as input: a raw byte dump (`cat /dev/ttyUSB0 > dump.bin`, no times; times are
synthesised from a nominal baud rate, 10 bits per byte) and an XCTU console log (CSV lines
`date time,index,SENT|RECV,HEX`). "auto" tells them apart by their bytes, and a file that is
none of them (JSON, text: no capture header, no XCTU line, no XBee API frame whose checksum
checks) is a CaptureError, not a one-record raw dump. A capture whose magic is damaged but
whose header checks with the magic restored is read, with that damage reported at byte 0.

Not covered: files larger than memory (the reader loads the file at once; captures are a few
MB per hour).
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import logging
import os
import struct
import tempfile
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

log = logging.getLogger("wmsn.capture")

__all__ = [
    "MAGIC",
    "Capture",
    "CaptureDamage",
    "CaptureError",
    "CaptureRecord",
    "CaptureWriter",
    "Direction",
    "capture_folder_problem",
    "read_capture",
]

Direction = Literal["rx", "tx", "tick"]
CaptureFormat = Literal["wcap", "raw", "xctu"]  # the readers' registry: CAPTURE_READERS

MAGIC = b"\x89WCAP\r\n\x1a"
VERSION = 1
_HEAD = struct.Struct(">HI")  # version, meta length
_REC = struct.Struct(">BIqq")  # direction, length, mono_ns, wall_ns
_CRC = struct.Struct(">I")
_DIR_CODE: dict[str, int] = {"rx": 1, "tx": 2, "tick": 3}
_CODE_DIR: dict[int, Direction] = {1: "rx", 2: "tx", 3: "tick"}
MAX_RECORD = 1 << 20  # a record longer than this is treated as corruption


class CaptureError(ValueError):
    """A file that is no capture of any known kind, or a header that cannot be trusted."""


@dataclass(frozen=True, slots=True)
class CaptureRecord:
    """One chunk: `rx` = read from the port, `tx` = written to it; times in nanoseconds."""

    direction: Direction
    mono_ns: int
    wall_ns: int
    data: bytes


@dataclass(frozen=True, slots=True)
class CaptureDamage:
    """Where a capture stops being trustworthy: byte offset, index of the next record, why."""

    offset: int
    record_index: int
    reason: str

    def __str__(self) -> str:
        return f"damaged at byte {self.offset} (record {self.record_index}): {self.reason}"


@dataclass(slots=True)
class Capture:
    """A capture as read: records in file order, the format, and the first damage if any."""

    records: list[CaptureRecord]
    format: CaptureFormat
    damage: CaptureDamage | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    damages: list[CaptureDamage] = field(default_factory=list)


class CaptureWriter:
    """Append-only capture writer; each `write` is one record, written to the OS at once.

    Times default to `time.monotonic_ns()` and `time.time_ns()`; pass them to record simulated
    time. `fsync=True` also forces each record to the disk (slower; a `kill -9` does not need it,
    a power cut does).

    A write that fails (a full disk, most often) never raises and never leaves half a record:
    the file is cut back to its last whole record, the writer pauses (`paused` says why,
    "capture paused: disk full") and counts what it could not keep (`dropped`), and the first
    write after RESUME_S tries again, so it resumes by itself once space returns. A capture
    opened on a full disk starts paused. A folder that is missing or read-only still raises
    OSError at open: that is a setting to fix, not a fault to ride out
    (`capture_folder_problem` says so in one sentence before the gateway starts).
    """

    RESUME_S = 1.0

    def __init__(
        self,
        path: str | os.PathLike[str],
        meta: dict[str, Any] | None = None,
        *,
        fsync: bool = False,
    ) -> None:
        self.path = Path(path)
        self._fsync = fsync
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        meta_bytes = json.dumps(meta or {}, sort_keys=True, separators=(",", ":")).encode()
        head = MAGIC + _HEAD.pack(VERSION, len(meta_bytes)) + meta_bytes
        self._header: bytes | None = head + _CRC.pack(zlib.crc32(head))  # None once written
        self._good = 0  # bytes of whole records (and the header) in the file
        self.records = 0
        self.dropped = 0
        self.paused: str | None = None
        self._retry_at = 0.0
        self._emit(b"")

    def _emit(self, blob: bytes) -> bool:
        """Write the header if it is still owed, then `blob`; False (and paused) on failure."""
        if self._fd is None:
            raise ValueError(f"capture {self.path} is closed")
        if self.paused is not None and time.monotonic() < self._retry_at:
            return False
        data = (self._header or b"") + blob
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view) :]
            if self._fsync:
                os.fsync(self._fd)
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._good)
                os.lseek(self._fd, self._good, os.SEEK_SET)
            if self.paused is None:
                full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
                self.paused = "capture paused: " + ("disk full" if full else str(exc.strerror))
                log.warning(
                    "%s (%s); records are dropped until it can write", self.paused, self.path
                )
            self._retry_at = time.monotonic() + self.RESUME_S
            return False
        if self.paused is not None:
            log.warning("capture %s resumed after %d dropped records", self.path, self.dropped)
            self.paused = None
        self._good += len(data)
        self._header = None
        return True

    def write(
        self,
        direction: Direction,
        data: bytes,
        mono_ns: int | None = None,
        wall_ns: int | None = None,
    ) -> None:
        """Append one record, or count it in `dropped` while the writer is paused."""
        code = _DIR_CODE.get(direction)
        if code is None:
            raise ValueError(f"direction must be 'rx', 'tx' or 'tick', got {direction!r}")
        if direction == "tick" and data:
            raise ValueError("a tick record carries no data")
        if len(data) > MAX_RECORD:
            raise ValueError(f"a record holds at most {MAX_RECORD} bytes, got {len(data)}")
        mono = time.monotonic_ns() if mono_ns is None else mono_ns
        wall = time.time_ns() if wall_ns is None else wall_ns
        rec = _REC.pack(code, len(data), mono, wall) + bytes(data)
        if self._emit(rec + _CRC.pack(zlib.crc32(rec))):
            self.records += 1
        else:
            self.dropped += 1

    def stats(self) -> dict[str, Any]:
        """For the health view: the file, records written and dropped, why it is paused."""
        return {
            "path": str(self.path),
            "records": self.records,
            "dropped": self.dropped,
            "paused": self.paused,
        }

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def capture_folder_problem(folder: str | os.PathLike[str]) -> str | None:
    """Why captures cannot be written into `folder`, as one sentence naming it, or None.

    The folder is created (with its parents) when missing. What is checked is what a setting
    can get wrong: a path that is a file, a folder that cannot be created, one the gateway
    may not create files in (read-only disk, permissions). A full disk is not a problem here:
    the writer starts paused and resumes once there is space (CaptureWriter)."""
    path = Path(folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        return f"capture folder {path} is not a folder"
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename and str(exc.filename) != str(path) else ""
        return f"capture folder {path} cannot be created{where}: {exc.strerror}"
    try:
        fd, probe = tempfile.mkstemp(prefix=".wmsn-probe-", dir=path)
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return None
        reason = "it is on a read-only disk" if exc.errno == errno.EROFS else exc.strerror
        return f"capture folder {path} cannot be written: {reason}"
    os.close(fd)
    os.unlink(probe)
    return None


# --- reading -------------------------------------------------------------------------------


def read_capture(
    path: str | os.PathLike[str],
    *,
    baud: int = 115200,
    format: CaptureFormat | Literal["auto"] = "auto",
) -> Capture:
    """Read a capture, a raw dump or an XCTU log; `baud` sets synthetic times of a raw dump.
    "auto" takes the first reader of CAPTURE_READERS that recognises the bytes; a file none
    recognises (JSON, text, an empty file: no capture header, XCTU line or XBee API frame)
    is a CaptureError saying so, and so is a capture whose damaged magic cannot be trusted."""
    blob = Path(path).read_bytes()
    for reader in CAPTURE_READERS:
        if reader.format == format or (format == "auto" and reader.recognises(blob)):
            return reader.read(blob, baud)
    if format == "auto":
        raise CaptureError(_not_a_capture(blob))
    raise ValueError(
        f"unknown capture format {format!r}; expected auto or one of "
        + ", ".join(r.format for r in CAPTURE_READERS)
    )


def iter_records(capture: Capture, direction: Direction | None = None) -> Iterator[CaptureRecord]:
    """The records of `capture`, optionally only one direction."""
    for r in capture.records:
        if direction is None or r.direction == direction:
            yield r


def _read_wcap(blob: bytes) -> Capture:
    n = len(blob)
    base = len(MAGIC)
    if n < base + _HEAD.size:
        raise CaptureError(f"capture header is cut short: {n} bytes, need {base + _HEAD.size}")
    version, meta_len = _HEAD.unpack_from(blob, base)
    if version > VERSION:
        raise CaptureError(f"capture version {version} is newer than this reader ({VERSION})")
    end = base + _HEAD.size + meta_len
    if end + 4 > n:
        raise CaptureError(f"capture header is cut short: meta needs {meta_len} bytes")
    (crc,) = _CRC.unpack_from(blob, end)
    if crc != zlib.crc32(blob[:end]):
        raise CaptureError("capture header CRC mismatch: the header is corrupted")
    try:
        meta = json.loads(blob[base + _HEAD.size : end] or b"{}")
    except ValueError as exc:
        raise CaptureError(f"capture metadata is not JSON: {exc}") from None
    records: list[CaptureRecord] = []
    damages: list[CaptureDamage] = []
    pos = end + 4
    while pos < n:
        rec, why = _record_at(blob, pos)
        if rec is not None:
            records.append(rec[0])
            pos = rec[1]
            continue
        damages.append(CaptureDamage(pos, len(records), why))
        nxt = _resync(blob, pos + 1)
        if nxt is None:
            break
        pos = nxt
    return Capture(records, "wcap", damages[0] if damages else None, meta, damages)


def _record_at(blob: bytes, pos: int) -> tuple[tuple[CaptureRecord, int] | None, str]:
    n = len(blob)
    if pos + _REC.size > n:
        return None, f"truncated: record header needs {_REC.size} bytes, {n - pos} left"
    code, length, mono, wall = _REC.unpack_from(blob, pos)
    direction = _CODE_DIR.get(code)
    if direction is None:
        return None, f"bad direction byte 0x{code:02X} (expected 0x01 rx, 0x02 tx or 0x03 tick)"
    if length > MAX_RECORD:
        return None, f"record length {length} exceeds the {MAX_RECORD}-byte limit"
    stop = pos + _REC.size + length
    if stop + 4 > n:
        return None, f"truncated: record needs {stop + 4 - pos} bytes, {n - pos} left"
    (crc,) = _CRC.unpack_from(blob, stop)
    if crc != zlib.crc32(blob[pos:stop]):
        return None, "record CRC mismatch"
    return (CaptureRecord(direction, mono, wall, blob[pos + _REC.size : stop]), stop + 4), ""


def _resync(blob: bytes, start: int) -> int | None:
    """The offset of the next record that checks, scanning forward from `start`."""
    n = len(blob)
    pos = start
    while pos + _REC.size + 4 <= n:
        # Candidates start with a direction byte; skip ahead with find() over the codes.
        cands = [p for p in (blob.find(bytes([c]), pos) for c in _CODE_DIR) if p >= 0]
        if not cands:
            return None
        pos = min(cands)
        rec, _ = _record_at(blob, pos)
        if rec is not None:
            return pos
        pos += 1
    return None


def _read_raw(blob: bytes, baud: int) -> Capture:
    """A raw dump as rx records split before each 0x7E, timed by bytes at `baud` (10 bits each)."""
    if baud <= 0:
        raise CaptureError(f"baud must be positive, got {baud}")
    records: list[CaptureRecord] = []
    starts = [0]
    k = blob.find(b"\x7e", 1)
    while k >= 0:
        starts.append(k)
        k = blob.find(b"\x7e", k + 1)
    for k, s in enumerate(starts):
        e = starts[k + 1] if k + 1 < len(starts) else len(blob)
        if e <= s:
            continue
        t = (e * 10 * 1_000_000_000) // baud  # the chunk is complete when its last byte is in
        records.append(CaptureRecord("rx", t, t, blob[s:e]))
    return Capture(records, "raw", None, {"baud": baud})


_XCTU_FORMATS = (
    "%Y-%m-%d %H:%M:%S.%f",
    "%Y/%m/%d %H:%M:%S.%f",
    "%d-%m-%Y %H:%M:%S.%f",
    "%m-%d-%Y %H:%M:%S.%f",
    "%d/%m/%Y %H:%M:%S.%f",
    "%m/%d/%Y %H:%M:%S.%f",
    "%Y-%m-%d %H:%M:%S",
    "%H:%M:%S.%f",
)


def _xctu_rows(text: str) -> Iterator[tuple[int, list[str]]]:
    for lineno, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        cells = [c.strip() for c in row]
        if any(c.upper() in ("SENT", "RECV") for c in cells):
            yield lineno, cells


def _looks_like_xctu(blob: bytes) -> bool:
    try:
        text = blob[:4096].decode("utf-8-sig")
    except UnicodeDecodeError:
        return False
    return any(True for _ in _xctu_rows(text))


def _time_format(cells: list[str]) -> str | None:
    """The first known format that parses every time cell of the file (one format per file,
    so 02-05-2015 and 13-05-2015 are not read day-first on one line and month-first on another)."""
    for fmt in _XCTU_FORMATS:
        try:
            for cell in cells:
                datetime.strptime(cell, fmt)
        except ValueError:
            continue
        return fmt
    return None


def _parse_time(cell: str, fmt: str) -> int | None:
    try:
        dt = datetime.strptime(cell, fmt).replace(tzinfo=timezone.utc)  # noqa: UP017
    except ValueError:
        return None
    if fmt.startswith("%H"):
        dt = dt.replace(year=1970, month=1, day=1)
    return int(dt.timestamp() * 1_000_000) * 1000


def _is_unescaped_frame(data: bytes) -> bool:
    """One whole AP=1 frame: delimiter, length that matches, valid checksum."""
    return (
        len(data) >= 5
        and data[0] == 0x7E
        and int.from_bytes(data[1:3], "big") == len(data) - 4
        and sum(data[3:]) & 0xFF == 0xFF
    )


def _read_xctu(blob: bytes) -> Capture:
    """An XCTU console log (Digi's "Console log files"): a session record
    `date,-,API|API2|AT|Serial,"description"`, then data records `date,id,SENT|RECV,HEX`.

    meta["api_mode"]: 1 when every data record is one whole unescaped frame (which an AP=1
    decoder reads right whatever the module's mode), else 2 for an API2 session, 1 for API.
    """
    text = blob.decode("utf-8-sig", errors="replace")
    records: list[CaptureRecord] = []
    damages: list[CaptureDamage] = []
    meta: dict[str, Any] = {}
    line_offsets = [0]
    for line in text.splitlines(keepends=True):
        line_offsets.append(line_offsets[-1] + len(line.encode("utf-8", errors="replace")))
    for row in csv.reader(io.StringIO(text)):
        cells = [c.strip() for c in row]
        if (
            len(cells) >= 3
            and cells[1] == "-"
            and cells[2].upper() in ("API", "API2", "AT", "SERIAL")
        ):
            meta["xctu_session"] = cells[2].upper()
            meta["xctu_description"] = ",".join(cells[3:])
            break
    rows = list(_xctu_rows(text))
    kinds = [
        next(i for i, c in enumerate(cells) if c.upper() in ("SENT", "RECV")) for _, cells in rows
    ]
    fmt = _time_format([cells[0] for (_, cells), k in zip(rows, kinds, strict=True) if k > 0])
    first: int | None = None
    for (lineno, cells), k in zip(rows, kinds, strict=True):
        where = line_offsets[min(lineno - 1, len(line_offsets) - 1)]
        direction: Direction = "tx" if cells[k].upper() == "SENT" else "rx"
        hexpart = "".join(cells[k + 1 :]).replace(" ", "").replace("-", "").replace(":", "")
        try:
            data = bytes.fromhex(hexpart)
        except ValueError:
            damages.append(
                CaptureDamage(where, len(records), f"line {lineno}: not hex: {hexpart[:40]!r}")
            )
            continue
        wall = _parse_time(cells[0], fmt) if k > 0 and fmt is not None else None
        if wall is None:
            wall = records[-1].wall_ns if records else 0
        if first is None:
            first = wall
        records.append(CaptureRecord(direction, wall - first, wall, data))
    if records and all(_is_unescaped_frame(r.data) for r in records):
        meta["api_mode"] = 1
    elif meta.get("xctu_session") in ("API", "API2"):
        meta["api_mode"] = 2 if meta["xctu_session"] == "API2" else 1
    return Capture(records, "xctu", damages[0] if damages else None, meta, damages)


@dataclass(frozen=True, slots=True)
class CaptureReader:
    """One capture format: how to recognise its bytes and how to read them (`baud`: the line
    rate for formats without times of their own)."""

    format: CaptureFormat
    recognises: Callable[[bytes], bool]
    read: Callable[[bytes, int], Capture]


_SNIFF_BYTES = 1 << 16  # how much of a file the recognisers look at


def _near_magic(blob: bytes) -> bool:
    """The capture magic, or a damaged one: at least 5 of its 8 bytes in place."""
    return sum(a == b for a, b in zip(blob[: len(MAGIC)], MAGIC, strict=False)) >= 5


def _holds_api_frames(blob: bytes) -> bool:
    """Whether the first _SNIFF_BYTES hold an XBee API frame of a known type whose checksum
    checks, escaped (AP=2) or not (AP=1): what makes bytes a raw dump of a coordinator's
    port rather than any file (a JSON or text file has none)."""
    from protocol.xbee import FrameDecoder
    from protocol.xbee.frames import UnknownFrame

    head = blob[:_SNIFF_BYTES]
    return any(
        not isinstance(f, UnknownFrame) for mode in (2, 1) for f in FrameDecoder(mode).feed(head)
    )


def _read_wcap_or_damaged(blob: bytes) -> Capture:
    """A capture; one whose magic is damaged is read when the rest of its header checks with
    the magic restored (the damage is reported at byte 0), else it is a CaptureError."""
    if blob.startswith(MAGIC):
        return _read_wcap(blob)
    seen = blob[: len(MAGIC)].hex(" ")
    try:
        cap = _read_wcap(MAGIC + blob[len(MAGIC) :])
    except CaptureError as exc:
        raise CaptureError(
            f"it starts like a capture but its magic is damaged ({seen}, expected "
            f"{MAGIC.hex(' ')}) and its header does not check with the magic restored ({exc})"
        ) from None
    damage = CaptureDamage(
        0, 0, f"the magic is damaged ({seen}); the header checks with the magic restored"
    )
    cap.damages.insert(0, damage)
    cap.damage = damage
    return cap


def _not_a_capture(blob: bytes) -> str:
    if not blob:
        return "not a capture: the file is empty"
    kind = "text" if _is_text(blob[:_SNIFF_BYTES]) else "binary"
    return (
        f"not a capture: this {kind} file of {len(blob)} bytes has no capture header, no XCTU "
        f"log line and no XBee API frame in its first {min(len(blob), _SNIFF_BYTES)} bytes"
    )


def _is_text(blob: bytes) -> bool:
    try:
        blob.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


# The capture readers' registry, in the order "auto" tries them; raw takes any bytes that
# hold an XBee API frame (with format="raw" it takes any bytes at all).
CAPTURE_READERS: tuple[CaptureReader, ...] = (
    CaptureReader("wcap", _near_magic, lambda blob, _: _read_wcap_or_damaged(blob)),
    CaptureReader("xctu", _looks_like_xctu, lambda blob, _: _read_xctu(blob)),
    CaptureReader("raw", _holds_api_frames, _read_raw),
)
