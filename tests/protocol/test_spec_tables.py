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


def _named_rows(heading: str) -> list[tuple[str, str, str]]:
    """(offset, size, field name) of every row of the table under `heading`: the name is the
    first word of the field cell (``node_id: the sender`` -> ``node_id``)."""
    lines = SPEC.read_text(encoding="utf-8").splitlines()
    nth = 2 if heading.endswith(" (2)") else 1
    heading = heading.removesuffix(" (2)")
    start = lines.index(next(x for x in lines if x.startswith("#") and heading in x))
    rows: list[tuple[str, str, str]] = []
    seen = 0
    for line in lines[start + 1 :]:
        if line.startswith("#"):
            break
        if line.startswith("| offset | size |"):
            seen += 1
            continue
        if seen == nth and line.startswith("|") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            match = re.match(r"[a-z_0-9]+", cells[2])
            assert match, line
            rows.append((cells[0], cells[1], match.group(0)))
        elif seen == nth and rows and not line.startswith("|"):
            break
    return rows


# Each layout's table in SPEC.md, and what follows its fields there: an entries row (with the
# entry layout, whose fields the row names with their sizes), block slots, the CRC.
_TABLES = {
    "DETECTION_HEADER": ("3.1 DetectionReport", None, ("blocks", "blocks", "crc16")),
    "BLOCK": ("3.1 DetectionReport (2)", None, ()),
    "RANGING_HEADER": ("3.2 RangingReport", "RANGING_ENTRY", ("entries", "crc16")),
    "VISION_HEADER": ("3.3 VisionReport", "VISION_ENTRY", ("entries", "crc16")),
    "NODE_STATUS": ("3.4 NodeStatus", None, ("crc16",)),
    "SYNC_BEACON": ("4. SyncBeacon", None, ("crc16",)),
}


def test_every_layout_has_a_spec_table() -> None:
    named = {getattr(L, k) for k in _TABLES} | {getattr(L, e) for _, e, _ in _TABLES.values() if e}
    assert named == set(L.ALL_LAYOUTS)


@pytest.mark.parametrize("name", sorted(_TABLES))
def test_spec_tables_name_every_field_at_its_offset(name: str) -> None:
    heading, entry, after = _TABLES[name]
    lay = getattr(L, name)
    rows = _named_rows(heading)
    offsets = lay.offsets()
    want = [(str(offsets[f.name]), str(f.size), f.name) for f in lay.fields]
    assert rows[: len(want)] == want, heading
    assert [r[2] for r in rows[len(want) :]] == list(after), heading
    if entry is not None:
        ent = getattr(L, entry)
        line = next(
            x
            for x in SPEC.read_text(encoding="utf-8").splitlines()
            if x.startswith(f"| {lay.size} | {ent.size} n | entries:")
        )
        assert re.findall(r"([a-z_]+) \((\d+)\)", line) == [
            (f.name, str(f.size)) for f in ent.fields
        ]
