"""Poses and groups as CSV, for spreadsheets and MATLAB, and back (`replay --format csv`, the
API's `?format=csv` / `Accept: text/csv`).

A pose is one row: its JSON record (`PoseEstimated.pose_record`) with each vector split into
columns (`x, y, z`, `tracked_x` ..., `vx` ..., the covariance row by row as `cov_xx` ...
`cov_zz`) and `views` as node ids separated by spaces.
A group is one row per view: the group's fields repeated, then the view's `node, t_claimed,
t_est, sigma`. Numbers are written with Python's shortest round-trip form, booleans as
`true`/`false`, a missing value as an empty cell, so `read_csv` gives back exactly the JSON
records (`to_csv` then `read_csv` is the identity on records the gateway writes).

What it does not do: carry fields the columns do not name (an unknown field is refused, so
nothing is dropped silently).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Iterable, Sequence
from typing import IO, Any

__all__ = [
    "GROUP_COLUMNS",
    "POSE_COLUMNS",
    "from_csv",
    "record_writer",
    "rows",
    "to_csv",
]

_VEC: dict[str, tuple[str, ...]] = {
    "position": ("x", "y", "z"),
    "tracked": ("tracked_x", "tracked_y", "tracked_z"),
}
_VEC["velocity"] = ("vx", "vy", "vz")
POSE_FIELDS: tuple[str, ...] = ("robot", "t", "index", "position", "views", "method")
POSE_FIELDS += ("reproj_rms_px", "tracked", "velocity", "accepted", "latency_s", "revision")
POSE_FIELDS += ("provisional", "covariance")
# The 3 x 3 covariance, row by row: cov_xx, cov_xy, ..., cov_zz.
_VEC["covariance"] = tuple(f"cov_{a}{b}" for a in "xyz" for b in "xyz")
# The store's stamps (gateway/io/store.py): the run and the UTC instant; records that never
# went through a store (replay) have none, and read back without them.
STAMPS = ("run", "t_wall")
POSE_FIELDS += STAMPS
POSE_COLUMNS: tuple[str, ...] = tuple(c for f in POSE_FIELDS for c in _VEC.get(f, (f,)))
GROUP_FIELDS = ("robot", "index", "t", "t_u_ms", "late", "revision", "spread_est_ms", *STAMPS)
VIEW_FIELDS = ("node", "t_claimed", "t_est", "sigma")
GROUP_COLUMNS: tuple[str, ...] = GROUP_FIELDS + VIEW_FIELDS

_INT = {"robot", "index", "revision", "node", "run"}
_BOOL = {"accepted", "late", "provisional"}
_STR = {"method"}


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _value(name: str, s: str) -> Any:
    if s == "":
        return None
    if name in _STR:
        return s
    if name in _BOOL:
        if s not in ("true", "false"):
            raise ValueError(f"column {name}: {s!r} is not true or false")
        return s == "true"
    if name in _INT:
        return int(s)
    return float(s)


def _check(record: dict[str, Any], known: Sequence[str], kind: str) -> None:
    extra = set(record) - set(known) - {"type"}
    if extra:
        raise ValueError(f"{kind} record has fields CSV does not carry: {sorted(extra)}")


def pose_row(p: dict[str, Any]) -> list[str]:
    _check(p, POSE_FIELDS, "pose")
    out: list[str] = []
    for f in POSE_FIELDS:
        v = p.get(f)
        if f == "covariance":
            flat = [c for row in v for c in row] if v is not None else [None] * 9
            out += [_cell(c) for c in flat]
        elif f in _VEC:
            out += [_cell(c) for c in (v if v is not None else (None,) * 3)]
        elif f == "views":
            out.append(" ".join(str(n) for n in v or ()))
        else:
            out.append(_cell(v))
    return out


def group_rows(g: dict[str, Any]) -> list[list[str]]:
    _check(g, (*GROUP_FIELDS, "views"), "group")
    head = [_cell(g.get(f)) for f in GROUP_FIELDS]
    return [head + [_cell(v.get(f)) for f in VIEW_FIELDS] for v in g["views"]]


def rows(kind: str, records: Iterable[dict[str, Any]]) -> list[list[str]]:
    """The CSV rows (header first) of pose or group records."""
    if kind == "pose":
        return [list(POSE_COLUMNS), *(pose_row(p) for p in records)]
    if kind == "group":
        return [list(GROUP_COLUMNS), *(r for g in records for r in group_rows(g))]
    raise ValueError(f"unknown record kind {kind!r}: pose or group")


def to_csv(kind: str, records: Iterable[dict[str, Any]]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows(kind, records))
    return buf.getvalue()


def from_csv(kind: str, text: str) -> list[dict[str, Any]]:
    """The records of `to_csv(kind, ...)`, as the JSON records they were written from."""
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    want = list(POSE_COLUMNS if kind == "pose" else GROUP_COLUMNS)
    if header != want:
        raise ValueError(f"not a {kind} CSV: the header is {header}, expected {want}")
    out: list[dict[str, Any]] = []
    for line, row in enumerate(reader, start=2):
        if len(row) != len(want):
            raise ValueError(f"line {line}: {len(row)} cells, expected {len(want)}")
        cells = dict(zip(want, row, strict=True))
        if kind == "pose":
            rec: dict[str, Any] = {"type": "pose"}
            for f in POSE_FIELDS:
                if f in _VEC:
                    vals = [_value(c, cells[c]) for c in _VEC[f]]
                    if f == "covariance" and not all(v is None for v in vals):
                        vals = [vals[0:3], vals[3:6], vals[6:9]]
                    rec[f] = None if all(v is None for v in vals) else vals
                elif f == "views":
                    rec[f] = [int(n) for n in cells[f].split()]
                elif f not in STAMPS or cells[f]:
                    rec[f] = _value(f, cells[f])
            out.append(rec)
        else:
            g = {"type": "group"}
            g.update((f, _value(f, cells[f])) for f in GROUP_FIELDS if f not in STAMPS or cells[f])
            view = {f: _value(f, cells[f]) for f in VIEW_FIELDS}
            prev = out[-1] if out else None
            if prev is not None and all(prev.get(f) == g.get(f) for f in GROUP_FIELDS):
                prev["views"].append(view)
            else:
                out.append({**g, "views": [view]})
    return out


def record_writer(file: IO[str], kind: str, fmt: str) -> Callable[[dict[str, Any]], None]:
    """A function writing one record to `file` as a JSON line (fmt "jsonl") or CSV rows
    (fmt "csv", the header before the first record)."""
    if fmt == "jsonl":
        import json

        def write_json(record: dict[str, Any]) -> None:
            file.write(json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n")

        return write_json
    if fmt != "csv":
        raise ValueError(f"unknown format {fmt!r}: jsonl or csv")
    writer = csv.writer(file, lineterminator="\n")
    writer.writerow(POSE_COLUMNS if kind == "pose" else GROUP_COLUMNS)

    def write_csv(record: dict[str, Any]) -> None:
        writer.writerows([pose_row(record)] if kind == "pose" else group_rows(record))

    return write_csv
