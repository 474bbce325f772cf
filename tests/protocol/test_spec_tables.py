"""SPEC.md covers every byte: each of its byte tables runs from offset 0 without gaps or
overlaps, and ends where protocol's encoder ends the message (for n entries where n varies)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from protocol import layout as L
from protocol.messages import (
    RangingEntry,
    RangingReport,
    VisionEntry,
    VisionReport,
    encode,
)

SPEC = Path(__file__).resolve().parents[2] / "protocol" / "SPEC.md"


def _tables() -> dict[str, list[tuple[str, str]]]:
    """Heading -> [(offset, size)] of every `| offset | size | ...` table under it."""
    tables: dict[str, list[tuple[str, str]]] = {}
    heading, rows, in_table = "", None, False
    for line in SPEC.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            heading, in_table = line.lstrip("# ").strip(), False
        elif line.startswith("| offset | size |"):
            key = heading if heading not in tables else heading + " (2)"
            rows = tables.setdefault(key, [])
            in_table = True
        elif in_table and line.startswith("|") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            assert rows is not None
            rows.append((cells[0], cells[1]))
        elif not line.startswith("|"):
            in_table = False
    return tables


def _eval(expr: str, n: int) -> int:
    # "7 + 3 n" -> 7 + 3 * n; only digits, n, + and spaces are allowed
    assert re.fullmatch(r"[0-9n +]+", expr), expr
    return int(eval(re.sub(r"(\d)\s*n", r"\1*n", expr), {"n": n}))


def _end(rows: list[tuple[str, str]], n: int) -> int:
    pos = 0
    for offset, size in rows:
        assert _eval(offset, n) == pos, f"gap or overlap at {offset!r} (expected {pos}), n={n}"
        pos += _eval(size, n)
    return pos


TABLES = _tables()


@pytest.mark.parametrize(
    ("heading", "size_for"),
    [
        ("3.1 DetectionReport (0x01), exactly 72 bytes", lambda n: L.DETECTION_REPORT_SIZE),
        ("3.1 DetectionReport (0x01), exactly 72 bytes (2)", lambda n: L.BLOCK_SIZE),
        (
            "3.2 RangingReport (0x03)",
            lambda n: len(encode(RangingReport(1, 0, tuple(RangingEntry(2, 5) for _ in range(n))))),
        ),
        (
            "3.3 VisionReport (0x04)",
            lambda n: len(encode(VisionReport(1, 0, tuple(VisionEntry(5, 0) for _ in range(n))))),
        ),
        ("3.4 NodeStatus (0x05), 28 bytes", lambda n: L.NODE_STATUS_SIZE),
        ("4. SyncBeacon (0x02), gateway -> node, 24 bytes", lambda n: L.SYNC_BEACON_SIZE),
    ],
)
def test_each_spec_table_covers_its_message_byte_for_byte(heading: str, size_for: object) -> None:
    rows = TABLES[heading]
    for n in (0, 1, 7):
        assert _end(rows, n) == size_for(n), (heading, n)  # type: ignore[operator]
